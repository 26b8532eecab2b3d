"""One module per `hpp` subcommand (see :mod:`hpp.cli`)."""
