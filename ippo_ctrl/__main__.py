"""``python -m ippo_ctrl``: the ``ippo-ctrl`` command line."""

from ippo_ctrl.cli import main

raise SystemExit(main())
