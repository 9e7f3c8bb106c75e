"""Pipeline stages: thin jobs that read their inputs, call lptpipe, and write one Parquet file per scene."""
