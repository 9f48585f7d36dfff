"""Benchmarks behind ``multiflex bench``: each prints a table (or one JSON object with
``--json``) comparing two or more things measured in the same run."""
