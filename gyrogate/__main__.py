from gyrogate.cli import main

raise SystemExit(main())
