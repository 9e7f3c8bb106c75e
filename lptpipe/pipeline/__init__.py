"""The stage runner: stages and their graph, parameters, fingerprints, per-scene records, locks and worker pools.

A stage (stage.py) reads its upstream outputs and writes one parquet row group per triplet (parquet_io.py);
run_pipeline (runner.py) runs, scene by scene, the stages whose output is missing or out of date (fingerprint.py).
Import from the modules; this package re-exports nothing.
"""
