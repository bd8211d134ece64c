"""`python -m mockplc`: see `mockplc._cli`."""

from mockplc._cli import main

raise SystemExit(main())
