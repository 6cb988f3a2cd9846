"""Alembic script directory of the memory's database (run through services/src/expres/services/memory/migrations.py)."""
