from avatar_station.cli import main

raise SystemExit(main())
