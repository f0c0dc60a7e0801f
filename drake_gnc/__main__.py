import sys

try:
    from drake_gnc.cli import console_main
except KeyboardInterrupt:  # Ctrl-C while the package loads
    print("error: interrupted; no output written", file=sys.stderr)
    raise SystemExit(130) from None

raise SystemExit(console_main())
