"""The Maze MDP verification of the FoDA paper (Figures 2 and 4, Theorem 5.2).

Run ``python -m experiments.maze [--quick] [--out DIR]``; see docs/maze.md.
"""
