"""Benchmarks: they print their figures and write JSON (bench/results/); tests never time anything."""
