from lmsim_zenoh.cli import main

raise SystemExit(main())
