"""Bearer-token auth with two roles.

Tokens are random (secrets.token_urlsafe, 256 bits) and only their SHA-256 is stored: a leaked
database does not leak working tokens. A slow password hash would buy nothing for tokens of
this entropy and would cost every request milliseconds.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from .db import Officer

ROLES = ("commander", "observer")
TOKEN_PREFIX = "uavc_"


class AuthError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Principal:
    name: str
    role: str

    @property
    def may_command(self) -> bool:
        return self.role == "commander"


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def add_officer(session: Session, name: str, role: str) -> str:
    """Create an officer (or give an existing one a new token and role); returns the token, shown once."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    name = name.strip()
    if not name or len(name) > 80:
        raise ValueError("officer name must be 1-80 characters")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    officer = session.scalar(select(Officer).where(Officer.name == name))
    if officer is None:
        session.add(Officer(name=name, role=role, token_hash=hash_token(token)))
    else:
        officer.role, officer.token_hash, officer.revoked = role, hash_token(token), False
    session.commit()
    return token


def revoke_officer(session: Session, name: str) -> bool:
    officer = session.scalar(select(Officer).where(Officer.name == name))
    if officer is None:
        return False
    officer.revoked = True
    session.commit()
    return True


def authenticate(session: Session, authorization: str | None) -> Principal:
    if not authorization:
        raise AuthError(401, "missing bearer token: send 'Authorization: Bearer <token>'")
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise AuthError(401, "malformed Authorization header: expected 'Bearer <token>'")
    officer = session.scalar(select(Officer).where(Officer.token_hash == hash_token(token.strip())))
    if officer is None or officer.revoked:
        raise AuthError(401, "unknown or revoked token")
    return Principal(officer.name, officer.role)
