"""classmap.services: the `classmap` command line, router, context-map and policy services."""
