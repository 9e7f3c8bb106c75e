"""The stage runner: DAG, fingerprints, manifests, locks, executors."""
