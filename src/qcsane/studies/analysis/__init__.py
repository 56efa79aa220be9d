"""Many runs at once: aggregation, statistics, the comparisons fixed before the runs, the report."""
