"""Benchmarks of comic, run as `comic bench NAME [ARGS]` (or `python -m comic.bench.NAME`).

Each module `comic.bench.<name>` has a `main()` whose last printed line is a JSON object of named
figures; `peer/` holds the learning benchmark's peer (Stable-Baselines3 PPO), a script run in its own
virtual environment. Importing this package imports nothing else.
"""
