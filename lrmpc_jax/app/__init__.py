"""The application layer: the ``lrmpc`` command line, the paper reproduction, reports and the benchmark suite."""
