"""Benchmarks, one module per ``python -m hmlib bench <what>`` (sim, model, train, learning,
untrained).

Each prints human-readable lines and, as its LAST line, one JSON object with the figures.
"""
