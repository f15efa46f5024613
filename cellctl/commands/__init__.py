"""One module per `cellctl` subcommand: `register(subparsers, parent)` adds it."""
