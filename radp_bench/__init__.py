"""radp_bench: MetaWorld benchmark environments, data collection, CLI, metrics and plots."""
