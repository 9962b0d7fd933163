"""`python -m rawtool`: the command line (what `torchrun … -m rawtool train SCENE` runs on each rank)."""

from rawtool.cli import main

main(prog_name="rawtool")
