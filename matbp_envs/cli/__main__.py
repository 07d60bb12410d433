from matbp_envs.cli.main import main

raise SystemExit(main())
