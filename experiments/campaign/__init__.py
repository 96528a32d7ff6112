"""The paper's experiment (Figures 5, 6, 7, A1) as a manifest of entries: run, merge, status, page."""
