"""Command-line interface of the controller: one subcommand per module."""
