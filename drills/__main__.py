"""`python -m drills ...`: the drill runner's command line (`cell drill ...` runs it)."""

from drills._cli import main

raise SystemExit(main())
