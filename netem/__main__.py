"""`python -m netem` == `bilateral netem`."""
import sys

from common.cli import main

sys.exit(main(["netem", *sys.argv[1:]]))
