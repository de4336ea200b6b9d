"""Benchmarks of the project's training speed (``make bench``; never part of ``make test``)."""
