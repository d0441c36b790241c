"""The `pact` command: one entry point whose subcommands belong to the packages that own them.

Nothing here knows what a subcommand does; each package's ``cli.register(app)`` adds its own.
"""
