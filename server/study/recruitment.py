"""Recruitment panels (Prolific, SONA, MTurk, or any that passes identifiers in the link).

A protocol's `recruitment:` section names the panel, the query parameters its link carries
(kept with the participant), which of them identifies the participant (one place per panel
participant: reopening the panel's link finds it again), and the URLs the page sends the
participant to at the end: `completion_url` (with the completion code), `screen_out_url` (a
screened-out or excluded participant) and `return_url` (shown after a withdrawal).

URL templates use `{name}` placeholders: `{completion_code}` (completion_url only) and any
kept parameter, e.g. `{PROLIFIC_PID}`; values are URL-encoded where they are put in.

Identifiers are personal data of a kind (they point at a panel account): they are stored on
the participant row, exported and shown to staff, but never written to a log or to the audit
log's payloads, and never put into the participant page's address (the server redirects to
the plain /p/{code})."""

from __future__ import annotations

import math
import re
import string
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal
from urllib.parse import quote, urlsplit

from pydantic import BaseModel, ConfigDict, Field, model_validator

Panel = Literal["prolific", "sona", "mturk", "custom"]
PANEL_NAMES = {"prolific": "Prolific", "sona": "SONA", "mturk": "MTurk", "custom": "the panel"}
# The parameters each panel's link carries, the first being the participant's identifier.
# SONA passes one code under whatever name the researcher's link uses (`id=%SURVEY_CODE%` is
# SONA's own example); a link using `survey_code=` sets `params: [survey_code]`.
PANEL_PARAMS: dict[str, tuple[str, ...]] = {
    "prolific": ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID"),
    "sona": ("id",),
    "mturk": ("workerId", "assignmentId", "hitId"),
}
# MTurk shows a HIT's page before it is accepted with this assignment id: nothing to create.
MTURK_PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"
PARAM_NAME = r"^[A-Za-z][A-Za-z0-9_]{0,39}$"
# Panel identifiers are short tokens (Prolific: 24 hex digits, MTurk: upper-case
# alphanumerics, SONA: digits); anything else is refused, so nothing odd is stored or echoed.
MAX_VALUE = 128
# Codes the platform makes, usable in a URL template besides the kept parameters: the
# participant's completion code, and the system check's screen-out code (client_record.py).
EXTRA_PLACEHOLDERS = {
    "completion_url": ("completion_code",),
    "screen_out_url": ("screen_out_code",),
}
VALUE = re.compile(r"^[A-Za-z0-9._~-]+$")
# How each panel spells its identifiers, so that one person is one place whatever the case
# their link arrives in: Prolific's are lower-case hex, MTurk's worker ids upper-case, SONA's
# survey codes digits (case-folded all the same); a custom panel's are kept as given unless
# its protocol says `id_case` (docs/protocols.md).
ID_CASE: dict[str, str] = {"prolific": "lower", "mturk": "upper", "sona": "lower", "custom": "keep"}
MAX_PLACES = 100_000


class RecruitmentError(ValueError):
    """Bad panel parameters in a link: the message says which and why (nothing was changed)."""


def _placeholders(template: str) -> list[str]:
    """The `{name}` placeholders of a URL template; ValueError for anything fancier."""
    out = []
    try:
        parsed = list(string.Formatter().parse(template))
    except ValueError as exc:  # an unmatched brace
        raise ValueError(f"not a valid template ({exc})") from None
    for _, name, spec, conv in parsed:
        if name is None:
            continue
        if spec or conv or not name:
            raise ValueError("placeholders are plain {name}s (no format spec)")
        out.append(name)
    return out


class Recruitment(BaseModel):
    model_config = ConfigDict(extra="forbid")

    panel: Panel
    # the link's query parameters to keep; default: the panel's (PANEL_PARAMS)
    params: (
        Annotated[
            list[Annotated[str, Field(pattern=PARAM_NAME)]], Field(min_length=1, max_length=10)
        ]
        | None
    ) = None
    # which kept parameter identifies the participant; default: the first of `params`
    id_param: str | None = None
    completion_url: str | None = None
    screen_out_url: str | None = None
    return_url: str | None = None
    # seconds the debrief (or the screen-out message) is shown before the page redirects
    redirect_after_s: Annotated[float, Field(ge=0, le=120)] = 10.0
    # how the identifier is normalised (default: the panel's, ID_CASE)
    id_case: Literal["lower", "upper", "keep"] | None = None
    # the participants the study aims for: the open link makes at most this many places plus
    # a margin (PSNLAB_OPEN_LINK_PLACE_MARGIN); `max_places` sets the cap itself instead
    target_n: Annotated[int, Field(ge=1, le=MAX_PLACES)] | None = None
    max_places: Annotated[int, Field(ge=1, le=MAX_PLACES)] | None = None

    @model_validator(mode="after")
    def _consistent(self) -> Recruitment:
        if self.params is None:
            if self.panel == "custom":
                raise ValueError("params: a custom panel names the query parameters to keep")
            self.params = list(PANEL_PARAMS[self.panel])
        if len(set(self.params)) != len(self.params):
            raise ValueError("params must not repeat")
        if self.id_case is None:
            self.id_case = ID_CASE[self.panel]  # type: ignore[assignment]
        if self.id_param is None:
            self.id_param = self.params[0]
        elif self.id_param not in self.params:
            raise ValueError(
                f"id_param {self.id_param!r} is not one of params ({', '.join(self.params)})"
            )
        for name in ("completion_url", "screen_out_url", "return_url"):
            template = getattr(self, name)
            if template is None:
                continue
            allowed = [*self.params, *EXTRA_PLACEHOLDERS.get(name, ())]
            try:
                fields = _placeholders(template)
            except ValueError as exc:
                raise ValueError(f"{name}: {exc}") from None
            for f in fields:
                if f not in allowed:
                    raise ValueError(
                        f"{name}: unknown placeholder {{{f}}} (allowed: "
                        + ", ".join(f"{{{a}}}" for a in allowed)
                        + ")"
                    )
            _check_url(name, template)
        return self

    @property
    def panel_name(self) -> str:
        return PANEL_NAMES[self.panel]

    def parse(self, query: Sequence[tuple[str, str]]) -> dict[str, str]:
        """The kept parameters of a link's query (a list of pairs, repeats included), checked;
        raises RecruitmentError. Parameters the protocol does not keep are ignored."""
        keep = self.params or []
        out: dict[str, str] = {}
        for name, value in query:
            if name not in keep:
                continue
            if name in out:
                raise RecruitmentError(f"{name} is given more than once")
            if not value:
                raise RecruitmentError(f"{name} is empty")
            if len(value) > MAX_VALUE:
                raise RecruitmentError(f"{name} is longer than {MAX_VALUE} characters")
            if not VALUE.match(value):
                raise RecruitmentError(f"{name} may contain only letters, digits and . _ ~ -")
            out[name] = value
        if self.id_param in out:  # the identifier as the panel spells it (ID_CASE)
            out[self.id_param] = self.normalise_id(out[self.id_param])
        return out

    def normalise_id(self, value: str) -> str:
        """The panel's identifier in its one spelling (`id_case`)."""
        if self.id_case == "lower":
            return value.lower()
        if self.id_case == "upper":
            return value.upper()
        return value

    def require_id(self, ids: Mapping[str, str]) -> str:
        pid = ids.get(self.id_param or "")
        if not pid:
            raise RecruitmentError(
                f"the link has no {self.id_param}: please open the study "
                f"from {self.panel_name} again"
            )
        if self.panel == "mturk" and any(  # a preview, whatever its spelling
            v.upper() == MTURK_PREVIEW for v in ids.values()
        ):
            raise RecruitmentError("this is a preview of the HIT: accept it to begin")
        return pid

    def place_cap(self, margin: float, margin_min: int, default: int) -> int:
        """How many places the open link may hold (docs/protocols.md): `max_places`, else
        `target_n` plus max(margin x target_n, margin_min), else `default`."""
        if self.max_places is not None:
            return self.max_places
        if self.target_n is not None:
            return self.target_n + max(math.ceil(self.target_n * margin), margin_min)
        return default

    def render(
        self, template: str | None, ids: Mapping[str, str] | None, **codes: str | None
    ) -> str | None:
        """A URL template filled in, or None when it needs a value this participant lacks
        (e.g. they came by a per-participant link without the panel's parameters)."""
        if template is None or not ids:
            return None
        values = {k: quote(v, safe="") for k, v in ids.items()}
        values.update({k: quote(v, safe="") for k, v in codes.items() if v is not None})
        try:
            return template.format_map(values)
        except (KeyError, IndexError, ValueError):
            return None


def _check_url(name: str, template: str) -> None:
    # Placeholders stand for URL-safe values: check the URL with them filled in by one.
    sample = re.sub(r"\{[^{}]*\}", "x", template)
    parts = urlsplit(sample)
    local = parts.hostname in ("localhost", "127.0.0.1")
    if parts.scheme not in ("https", "http") or not parts.hostname:
        raise ValueError(f"{name}: an absolute https:// URL")
    if parts.scheme == "http" and not local:
        raise ValueError(f"{name}: https:// (plain http only for localhost)")


def panel_ids(p: Any) -> dict[str, str]:
    """A participant's kept panel parameters ({} when they have none)."""
    ids = p.panel_params
    return dict(ids) if isinstance(ids, dict) else {}


def final_urls(recruitment: Recruitment | None, p: Any) -> dict[str, Any]:
    """What the participant page needs at the end: where to send them, if anywhere. Computed
    for this participant only (the values are theirs); empty without a recruitment section
    or without panel parameters."""
    ids = panel_ids(p)
    if recruitment is None:
        return {}
    if not ids:  # a deleted withdrawal keeps no identifiers: a return link needing none
        if p.status == "withdrawn" and p.panel and recruitment.return_url:
            if not _placeholders(recruitment.return_url):
                return {
                    "panel": recruitment.panel_name,
                    "redirect_after_s": recruitment.redirect_after_s,
                    "return_url": recruitment.return_url,
                }
        return {}
    out: dict[str, Any] = {
        "panel": recruitment.panel_name,
        "redirect_after_s": recruitment.redirect_after_s,
    }
    if p.status == "withdrawn":
        out["return_url"] = recruitment.render(recruitment.return_url, ids)
    elif p.excluded or p.status == "excluded":  # screened out (system check) or excluded
        check = getattr(p, "system_check", None) or {}
        out["redirect_url"] = recruitment.render(
            recruitment.screen_out_url, ids, screen_out_code=check.get("screen_out_code")
        )
    elif p.status == "completed" and p.completion_code:
        out["redirect_url"] = recruitment.render(
            recruitment.completion_url, ids, completion_code=p.completion_code
        )
    return out
