"""``python -m cbfirl.data``: generate (or find cached) datasets and report them."""

import sys

from cbfirl.data import main

sys.exit(main())
