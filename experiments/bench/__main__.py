"""``python -m experiments.bench``: the benchmark's command line (:mod:`experiments.bench.cli`).

Quick mode compiles a dozen tiny programs: skipping LLVM's expensive passes
compiles them faster on a CPU (as tests/conftest.py does). The flag is set
before JAX is imported; the backend reads ``XLA_FLAGS`` when first used.
"""
import os
import sys

QUICK_XLA_FLAGS = "--xla_llvm_disable_expensive_passes=true"

if __name__ == "__main__":
    if "--quick" in sys.argv[1:]:
        os.environ.setdefault("XLA_FLAGS", QUICK_XLA_FLAGS)
    from experiments.bench.cli import main

    raise SystemExit(main())
