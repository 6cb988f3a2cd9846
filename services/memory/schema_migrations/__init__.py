"""Alembic script directory of the memory's database (run through services/memory/migrations.py)."""
