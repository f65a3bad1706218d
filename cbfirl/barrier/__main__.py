"""``python -m cbfirl.barrier``: train a barrier on an env's cached state sets."""

import sys

from cbfirl.barrier import main

sys.exit(main())
