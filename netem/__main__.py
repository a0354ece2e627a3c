from netem.cli import main

raise SystemExit(main())
