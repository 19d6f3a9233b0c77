"""Settings for the whole suite."""

import signal

# A shell starts background jobs with SIGINT ignored, and child processes inherit an
# ignored signal: the tests that interrupt rtfit need the disposition a user's shell gives.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
