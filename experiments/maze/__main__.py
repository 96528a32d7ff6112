"""Entry point: ``python -m experiments.maze [--quick] [--out DIR]``."""

from experiments.maze.main import main

if __name__ == "__main__":
    main()
