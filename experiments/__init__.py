"""Scripts reproducing the report's studies, the benchmarks, and the ``skyscene`` command line."""
