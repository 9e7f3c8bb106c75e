"""The bodies of the `lptpipe` commands, one module each (assembled in lptpipe/cli.py)."""
