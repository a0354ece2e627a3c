from input_station.cli import main

raise SystemExit(main())
