from hmlib.cli import main

raise SystemExit(main())
