"""Benchmarks, one module per ``python -m hmlib bench <what>`` (sim, model, train).

Each prints human-readable lines and, as its LAST line, one JSON object with the figures.
"""
