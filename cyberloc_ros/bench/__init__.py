"""Benchmarks behind ``cyberloc bench``: each prints a markdown table and writes JSON."""
