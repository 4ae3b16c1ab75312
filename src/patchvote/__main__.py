from patchvote.cli import main

raise SystemExit(main())
