"""``python -m vitraj.playback``: the ``play`` subcommand."""

import sys

from .cli import play_main

sys.exit(play_main(sys.argv[1:]))
