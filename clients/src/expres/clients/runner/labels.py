"""How a report names what it shows: models (methods, variants, steering) and splits, shared by the
tables (`report`) and the figures (`figures`)."""

from __future__ import annotations

from expres.clients.runner.config import METHOD_LABELS, unsteered

SPLIT_SHORT = {"in_distribution": "In-dist", "ood": "OOD", "source": "Source"}


def label(model: str) -> str:
    plain = unsteered(model)
    method, at, variant = plain.partition("@")
    name = METHOD_LABELS.get(method, method) + (f" @{variant}" if at else "")
    return name if plain == model else f"{name} + steering"
