"""`python -m slave` == `bilateral slave`."""
import sys

from common.cli import main

sys.exit(main(["slave", *sys.argv[1:]]))
