"""`expres keys create|list|revoke|set-role|bind|unbind` and `expres audit`: the memory service's keys and audit trail,
over HTTP with an admin key (argparse only at import; the handlers import the SDK client)."""

from __future__ import annotations

import argparse
import json
import os
from typing import TYPE_CHECKING

from expres.schemas import defaults
from expres.schemas.auth import ROLE_DUTIES, ROLES, KeyUpdate

if TYPE_CHECKING:
    from expres.clients.cli import CommandTree
    from expres.clients.sdk import MemoryClient


def _client(args: argparse.Namespace) -> MemoryClient:
    from expres.clients.sdk import MemoryClient

    return MemoryClient(args.memory_url, api_key=args.api_key or os.environ.get("EXPRES_API_KEY"))


def _keys(args: argparse.Namespace) -> int:
    from expres.clients.sdk.errors import ExpresError

    with _client(args) as memory:
        try:
            if args.keys_action == "create":
                created = memory.create_key(args.name, args.role, args.site)
                bound = f", bound to site {created.site!r}" if created.site else ""
                print(
                    f"created key {created.name!r} with the role {created.role}{bound}; it is shown only now:"
                )
                print(created.key)
            elif args.keys_action == "list":
                listing = memory.list_keys(include_revoked=args.all)
                for key in listing.items:
                    revoked = f"  revoked {key.revoked_at:%Y-%m-%d %H:%M:%S}" if key.revoked_at else ""
                    site = key.site or "*"
                    print(
                        f"{key.name:24} {key.role:9} {site:16} {key.prefix}...  "
                        f"{key.created_at:%Y-%m-%d %H:%M:%S}{revoked}"
                    )
                if not listing.items:
                    print("no keys")
            elif args.keys_action in ("set-role", "bind", "unbind"):
                if args.keys_action == "set-role":
                    change = (
                        KeyUpdate(role=args.role, site=None) if args.unbind else KeyUpdate(role=args.role)
                    )
                else:
                    change = KeyUpdate(site=args.site if args.keys_action == "bind" else None)
                changed = memory.update_key(args.name, change)
                where = f"site {changed.site!r}" if changed.site else "every site"
                print(
                    f"key {changed.name!r} now has the role {changed.role} for {where} (everywhere within "
                    "EXPRES_AUTH_CACHE_S)"
                )
            else:
                revoked_key = memory.revoke_key(args.name)
                print(f"revoked key {revoked_key.name!r}: refused everywhere within EXPRES_AUTH_CACHE_S")
        except (ExpresError, ValueError) as exc:  # a ValueError: refused before sending (pydantic)
            print(f"error: {exc}")
            return 1
    return 0


def _audit(args: argparse.Namespace) -> int:
    from expres.clients.sdk.errors import ExpresError

    with _client(args) as memory:
        try:
            page = memory.audit(limit=args.limit, actor=args.actor, path_prefix=args.path)
        except ExpresError as exc:
            print(f"error: {exc}")
            return 1
    for entry in page.items:
        if args.json:
            print(json.dumps(entry.model_dump(mode="json")))
            continue
        via = f" via {entry.via}" if entry.via else ""
        print(
            f"{entry.at:%Y-%m-%d %H:%M:%S} {entry.actor}{via} ({entry.role}) {entry.method} {entry.path} -> {entry.status}"
        )
    return 0


def _connection(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--memory-url", default=os.environ.get("EXPRES_MEMORY_URL", defaults.MEMORY_URL))
    parser.add_argument(
        "--api-key", help="an admin key (for keys) or operator key (for audit); default EXPRES_API_KEY"
    )


def register(tree: CommandTree) -> None:
    keys = tree.command(
        "keys", "API keys with roles (robot, operator, service, admin), kept by the memory", _keys
    )
    keys.epilog = "roles: " + "; ".join(f"{role}: {duty}" for role, duty in ROLE_DUTIES.items())
    actions = keys.add_subparsers(dest="keys_action", metavar="ACTION", required=True)
    create = actions.add_parser("create", help="a new key, printed once")
    create.add_argument("--name", required=True, help="who holds it, e.g. robot-7 (letters, digits, . _ -)")
    create.add_argument("--role", required=True, choices=ROLES)
    create.add_argument(
        "--site", help="bind a robot key to this one site: it acts and reads there only (default: every site)"
    )
    listing = actions.add_parser("list", help="the active keys (never the keys themselves)")
    listing.add_argument("--all", action="store_true", help="revoked keys too")
    revoke = actions.add_parser("revoke", help="refuse a key from now on")
    revoke.add_argument("name")
    set_role = actions.add_parser("set-role", help="give a key another role")
    set_role.add_argument("name")
    set_role.add_argument("role", choices=ROLES)
    set_role.add_argument(
        "--unbind", action="store_true", help="also drop the key's site (needed to leave the robot role)"
    )
    bind = actions.add_parser("bind", help="bind a robot key to one site")
    bind.add_argument("name")
    bind.add_argument("site")
    unbind = actions.add_parser("unbind", help="let a robot key act for every site again")
    unbind.add_argument("name")
    for parser in (create, listing, revoke, set_role, bind, unbind):
        _connection(parser)
    audit = tree.command("audit", "the audit trail of state-changing calls, newest first", _audit)
    audit.add_argument("--limit", type=int, default=50)
    audit.add_argument("--actor", help="only this key name's calls")
    audit.add_argument("--path", help="only paths starting so, e.g. /v1/adapters")
    audit.add_argument("--json", action="store_true", help="one JSON object per line")
    _connection(audit)
