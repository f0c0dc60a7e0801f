from drake_gnc.cli import main

raise SystemExit(main())
