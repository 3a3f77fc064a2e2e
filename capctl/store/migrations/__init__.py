"""The schema's Alembic environment: ``env.py`` and one revision per schema version under
``versions/`` (docs/results-db.md, Migrations). :mod:`capctl.store.migrate` builds its
configuration in code; nothing here is a file a user must find."""
