"""Request bodies of the REST API, validated by pydantic (errors answer 422 naming the field).

Types are strict (``"yes"`` is not a bool: 422).  Session names become folder names under the
sessions directory, so they are restricted to a safe alphabet: no separators, no leading dot,
no ``..``, at most 64 characters.

Not here: response shapes (plain dicts from the controller and views.py).
"""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictBool

SESSION_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def check_session_name(name: str) -> str:
    """Return ``name`` if it is a safe session folder name, else raise ValueError saying why."""
    if not name:
        raise ValueError("must not be empty")
    if "/" in name or "\\" in name:
        raise ValueError("must not contain path separators ('/' or '\\')")
    if ".." in name:
        raise ValueError("must not contain '..'")
    if len(name) > 64:
        raise ValueError(f"must be at most 64 characters (got {len(name)})")
    if not SESSION_NAME_RE.fullmatch(name):
        raise ValueError("must start with a letter or digit and contain only letters, digits, '_', '-' and '.'")
    return name


SessionName = Annotated[str, AfterValidator(check_session_name),
                        Field(description="folder name of the session: [A-Za-z0-9][A-Za-z0-9_.-]{0,63}",
                              examples=["take-001"])]


class StartSession(BaseModel):
    """POST /api/session/start: the session's name and whether to record it."""

    model_config = ConfigDict(extra="forbid")
    name: SessionName
    record: StrictBool = Field(False, description="write the take to the sessions folder")


class ReplayRequest(BaseModel):
    """POST /api/replay: which recording, and whether to reuse its recorded blobs."""

    model_config = ConfigDict(extra="forbid")
    session: SessionName = Field(description="a recording listed by GET /api/sessions")
    blobs: StrictBool = Field(False, description="use the recorded blobs.csv instead of detecting again")
