"""The benchmark: policy registry, experiments, parallel runner, tables and plots (``hydra-env bench``)."""
