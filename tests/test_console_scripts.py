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
    # commands of the packaged modules only: experiments/ is not installed
    assert not any(re.search(r"^python -m experiments\.(compare|sensitivity|plot|agreement)", b, re.M)
                   for b in blocks)


def test_sensitivity_script_sweeps_eta0():
    from foda_jax import sensitivity

    args = sensitivity.parser().parse_args([])
    assert args.eta0 == [5.0, 10.0, 15.0] and args.tasks == ["cheetah-run", "walker-run"]
