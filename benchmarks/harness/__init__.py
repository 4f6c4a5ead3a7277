"""What the benchmark drivers share: statistics, results files, runs and reports. Nothing here measures."""
