"""The ground every params section stands on: the repository's places, the error, the section base class."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict

from rugbot.errors import RugbotError

REPO_ROOT = Path(__file__).resolve().parent.parent.parent
PARAMS_DIR = REPO_ROOT / "params"
PROFILES = ("paper", "quick")


class ParamsError(RugbotError, ValueError):
    """A params file that does not validate; ``str()`` is the one-line reason."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def stable_hash(obj, n: int = 16) -> str:
    """A short hash of a JSON-serialisable object that does not depend on dict order."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:n]
