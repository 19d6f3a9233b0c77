"""Sub-commands of the ``rtfit`` command line, one module each (see ``rtfit.cli``)."""
