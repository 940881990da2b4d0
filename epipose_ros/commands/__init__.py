"""The `epipose` subcommands that are more than a few lines."""
