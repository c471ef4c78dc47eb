"""Benchmarks (not tests): each module a script that prints numbers, contenders side by side in one run: ``python -m bench.<name>``."""
