"""Episode metrics, statistics, plots and rendering."""
