"""Sub-commands of the ``rtfit`` command line, one module each (see ``rtfit.cli``).

``_args`` holds what they share: argparse converters for sizes, ranges, seeds and
output paths, and the one error type of bad arguments.
"""
