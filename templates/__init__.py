"""The report's Jinja2 templates and stylesheet.

This folder is installed as the package ``spinereport.templates`` (``pyproject.toml``
maps it there), so the report finds it through :mod:`importlib.resources` in a wheel as
in a checkout.
"""
