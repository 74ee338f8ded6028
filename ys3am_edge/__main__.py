from ys3am_edge.cli import main

raise SystemExit(main())
