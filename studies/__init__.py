"""Studies and their reports: the records the benchmarks wrote, read into tables and figures; the analysis
of each report is prose written by hand from those numbers (a markdown file beside its generator)."""
