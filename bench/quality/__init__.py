"""The reconstruction-quality benchmark's parts (``bench/bench_quality.py`` runs them)."""
