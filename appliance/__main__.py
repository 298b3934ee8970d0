"""`python -m appliance` is `nocturne`."""

import sys

from .cli import main

sys.exit(main())
