"""Command-line programs: simulate, analyze, experiment (and the sweep tools)."""
