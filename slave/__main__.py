"""`python -m slave` == `bilateral slave`."""
import sys

from common.cli import main
from common.runtime.shell import exit_process

exit_process(main(["slave", *sys.argv[1:]]))
