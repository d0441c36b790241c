"""`python -m pact` is the same as the `pact` console command."""

from pact.cli import main

main()
