"""Alembic revisions of the results database, one per schema version (``schema_version``)."""
