"""`python -m lptpipe`: the command line (what torchrun starts: `torchrun ... -m lptpipe train ...`)."""

from lptpipe.cli import main

main()
