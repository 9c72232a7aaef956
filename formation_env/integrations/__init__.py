"""Integrations with other libraries, each imported only when used (their dependencies are not
the package's): :mod:`formation_env.adapters.benchmarl`."""
