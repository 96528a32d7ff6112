"""The console scripts that pyproject installs resolve, and the README's shell commands name them."""
import importlib
import pathlib
import re
import tomllib

ROOT = pathlib.Path(__file__).parents[1]


def scripts():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def test_every_console_script_is_a_callable():
    for name, target in scripts().items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), name


def test_readme_commands_name_installed_scripts():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```\n(.*?)```", readme, re.S)
    used = {m for b in blocks for m in re.findall(r"^(foda-[a-z]+)", b, re.M)}
    assert used and used <= set(scripts()), used - set(scripts())
    # one spelling a command: the console script, never its module (foda_jax's or a shim's)
    assert not any(re.search(r"^python -m (experiments|foda_jax(\.analysis)?)\.(compare|sensitivity|plot|agreement)\b",
                             b, re.M) for b in blocks)


def test_sensitivity_script_sweeps_eta0():
    from foda_jax import sensitivity

    args = sensitivity.parser().parse_args([])
    assert args.eta0 == [5.0, 10.0, 15.0] and args.tasks == ["cheetah-run", "walker-run"]


def test_foda_commands_have_no_experiments_shim():
    """Each console script's command has one module, under foda_jax: no ``experiments.X`` re-export."""
    import importlib.util

    for target in scripts().values():
        name = target.split(":")[0].rsplit(".", 1)[-1]
        assert importlib.util.find_spec(f"experiments.{name}") is None, name


# a command that no longer exists: a removed shim or a diagnostic moved under experiments.diagnostics
STALE = re.compile(r"\bexperiments[./](compare|sensitivity|plot|agreement|stats|stability|cpu_peer|cpu_pieces|"
                   r"determinism|kernel_count|lr_cost|profile_chunk|resume_check|schedule_check)\b")


def test_docs_name_no_removed_experiments_module():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    stale = {p.name for p in pages if STALE.search(p.read_text())}
    assert not stale, sorted(stale)
