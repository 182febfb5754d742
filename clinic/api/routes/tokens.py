"""Tokens (admin only): create, list, rotate, revoke. Only hashes are stored; a token is shown once.

Every token expires (default: the service's ``token_lifetime_h``, one clinical shift). Rotation
is an admin's act, not the holder's: a holder who could renew its own token would let a stolen
one live for ever, which is what the expiry is there to prevent.
"""

from __future__ import annotations

from datetime import timedelta
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request

from clinic.api.deps import Admin, ClinicDep, audit_note, errors
from clinic.api.schemas import TokenCreate, TokenCreated, TokenPublic, TokenRotate
from clinic.repositories import TokenRepo
from clinic.security import (MAX_TOKEN_LIFETIME_S, MIN_TOKEN_LIFETIME_S, active_tokens,
                             expiry_after, format_instant, mint_token, parse_instant)

router = APIRouter(prefix="/tokens", tags=["tokens"])
TokenIdPath = Annotated[str, Path(max_length=64, examples=["0123456789ab"])]


def _public(row: dict) -> TokenPublic:
    return TokenPublic(**{k: row[k] for k in TokenPublic.model_fields})


def _issue(repo: TokenRepo, role: str, label: str, now: str, lifetime_s: float,
           created_by: str) -> TokenCreated:
    new = mint_token()
    repo.add(new.token_id, role, label, new.salt, new.hash, now, created_by,
             expiry_after(now, lifetime_s))
    return TokenCreated(**_public(repo.get(new.token_id)).model_dump(), token=new.token)


@router.post("", status_code=201, response_model=TokenCreated, responses=errors(),
             summary="Create a token for a role (the secret is returned once)",
             description="It expires after `lifetime_s` (default 12 h, one clinical shift).")
def create_token(body: TokenCreate, caller: Admin, clinic: ClinicDep, request: Request) -> TokenCreated:
    lifetime_s = body.lifetime_s or clinic.settings.token_lifetime_h * 3600.0
    with clinic.db.transaction() as conn:
        created = _issue(TokenRepo(conn), body.role.value, body.label, clinic.service.clock(),
                         lifetime_s, caller.token_id)
    audit_note(request, f"created token {created.token_id} role {body.role.value} "
                        f"expires {created.expires_at}")
    return created


@router.get("", response_model=list[TokenPublic], responses=errors(), summary="List tokens")
def list_tokens(caller: Admin, clinic: ClinicDep) -> list[TokenPublic]:
    with clinic.db.connect() as conn:
        return [_public(r) for r in TokenRepo(conn).list()]


@router.post("/{token_id}/rotate", status_code=201, response_model=TokenCreated,
             responses=errors(404, 409),
             summary="Replace a token by a new one of the same role and label; revoke the old one",
             description="The old token is refused from now on, or after `grace_s` seconds so its "
                         "holder can switch without a failed call. An expired token may be "
                         "rotated (that is how its holder gets a new one); a revoked one may not.")
def rotate_token(token_id: TokenIdPath, caller: Admin, clinic: ClinicDep, request: Request,
                 body: TokenRotate | None = None) -> TokenCreated:
    body = body or TokenRotate()
    now = clinic.service.clock()
    with clinic.db.transaction() as conn:
        repo = TokenRepo(conn)
        old = _rotatable(repo, token_id)
        created = _issue(repo, old["role"], old["label"], now, body.lifetime_s or _lifetime_s(old),
                         caller.token_id)
        # the grace never lengthens the old token's life
        until = format_instant(min(parse_instant(now) + timedelta(seconds=body.grace_s),
                                   parse_instant(old["expires_at"])))
        repo.revoke(token_id, until, replaced_by=created.token_id)
    audit_note(request, f"rotated token {token_id} -> {created.token_id} "
                        f"(old refused from {until})")
    return created


def _rotatable(repo: TokenRepo, token_id: str) -> dict:
    row = repo.get(token_id)
    if row is None:
        raise HTTPException(404, f"token {token_id!r} does not exist")
    if row["replaced_by"] is not None:
        raise HTTPException(409, f"token {token_id} was already rotated; its successor is "
                                 f"token {row['replaced_by']}")
    if row["revoked_at"] is not None:
        raise HTTPException(409, f"token {token_id} is revoked; create a new token instead")
    return row


def _lifetime_s(row: dict) -> float:
    """The lifetime ``row`` was issued with (its successor gets the same), within bounds."""
    issued_s = (parse_instant(row["expires_at"]) - parse_instant(row["created_at"])).total_seconds()
    return min(max(issued_s, MIN_TOKEN_LIFETIME_S), MAX_TOKEN_LIFETIME_S)


def _refuse_last_admin(repo: TokenRepo, row: dict, now: str) -> None:
    admins = [r["token_id"] for r in active_tokens(repo.with_role("admin"), now)]
    if admins == [row["token_id"]]:
        raise HTTPException(409, "refusing to revoke the last active admin token "
                                 "(rotate it instead, or create another admin token first)")


@router.delete("/{token_id}", response_model=TokenPublic, responses=errors(404, 409),
               summary="Revoke a token (it is refused with 401 from now on)",
               description="Also ends a rotated token's grace at once.")
def revoke_token(token_id: TokenIdPath, caller: Admin, clinic: ClinicDep, request: Request) -> TokenPublic:
    now = clinic.service.clock()
    with clinic.db.transaction() as conn:
        repo = TokenRepo(conn)
        row = repo.get(token_id)
        if row is None:
            raise HTTPException(404, f"token {token_id!r} does not exist")
        if row["revoked_at"] is not None and parse_instant(row["revoked_at"]) <= parse_instant(now):
            raise HTTPException(409, f"token {token_id} is already revoked")
        _refuse_last_admin(repo, row, now)
        repo.revoke(token_id, now)
        row = repo.get(token_id)
    audit_note(request, f"revoked token {token_id}")
    return _public(row)
