import sys

from baselines.methods import main, parse_args
from smile import GoesOnWhenClosed

sys.stdout, sys.stderr = GoesOnWhenClosed(sys.stdout), GoesOnWhenClosed(sys.stderr)
main(parse_args(), restore_signals=False)
