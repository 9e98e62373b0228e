"""`python -m master` == `bilateral master`."""
import sys

from common.cli import main
from common.runtime.shell import exit_process

exit_process(main(["master", *sys.argv[1:]]))
