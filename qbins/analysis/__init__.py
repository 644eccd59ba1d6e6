"""Analysis of a study directory: statistics, figures, the report. Reads only files."""
