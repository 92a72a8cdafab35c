from dpn.cli import main

raise SystemExit(main())
