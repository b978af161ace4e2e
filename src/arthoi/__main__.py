from arthoi.cli import main

raise SystemExit(main())
