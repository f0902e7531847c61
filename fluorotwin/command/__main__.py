"""``python -m fluorotwin.command``: an interactive session on a simulated C-arm."""

from .session import main

raise SystemExit(main())
