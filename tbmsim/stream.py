"""``python -m tbmsim stream``: a simulated TBM that sends every stroke to the service, as the
software on a real machine does, and carries out the plans it is advised.

The machine bores one episode of ``--site`` (its true ground and cutters, which the service does
not know) from ``env.reset(seed)``. After each stroke it sends ``POST /recommend`` with the
cutter lives, the cutters blocky rock broke, the penetration (mm per cutterhead revolution) and
thrust it measured, its ``tbm_id`` and the stroke number. It carries out the plan the answer
advises (``recommended_source``) and reports it with ``POST /feedback``: ``accepted`` for the
model's plan, ``modified`` with the performed plan where the rule's was advised and differs.

Site software retries after a timeout and may resend an old stroke; ``--retry-at K`` sends stroke
K twice (the second answer must be the stored one, the same ``recommendation_id``) and
``--stale-at K`` sends, after stroke K, a stroke number below it (it must get 409). One JSON line
at the end says what happened; a refused request or a broken contract exits 1.

Only the standard library's HTTP client is used: the simulation does not depend on the service.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from tbmsim.actions import plan_from_json
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv

__all__ = ["StreamError", "StreamReport", "StreamRequest", "stream_machine"]


class StreamError(RuntimeError):
    """The service refused a stroke the machine had to send, or broke its contract."""


@dataclass
class StreamRequest:
    """One simulated machine's run against a service."""

    url: str
    """The service's base URL, e.g. http://127.0.0.1:8000."""
    site: SiteConfig
    """The machine's true site: how its cutters wear and break."""
    tbm_id: str
    """The machine's id in the service's ledger."""
    strokes: int
    """How many strokes to bore (at most the site's strokes per episode)."""
    seed: int = 0
    """The episode the machine bores: ``env.reset(seed=seed)``."""
    first_stroke: int = 0
    """The stroke number of the first request (a new drive starts where the ledger allows)."""
    api_key: str | None = None
    """Sent as ``X-API-Key`` (a service run with ``TBM_API_KEY``)."""
    model: str | None = None
    """Ask this model by id (default: the service's choice for the TBM id)."""
    operator: str = "simulated-operator"
    """The name on the feedback rows."""
    retry_at: int | None = None
    """Send this stroke (counted from 0) twice, as after a timeout."""
    stale_at: int | None = None
    """After this stroke (counted from 0), send one with a lower stroke number: below the
    first stroke where that is at least 0, else the stroke before."""
    feedback: bool = True
    """Report each performed plan with ``POST /feedback``."""
    timeout: float = 30.0
    """Seconds to wait for each answer."""


@dataclass
class StreamReport:
    """What the run did, printed as one JSON line."""

    tbm_id: str
    strokes: int = 0
    first_stroke: int = 0
    last_stroke: int | None = None
    decisions: Counter = field(default_factory=Counter)
    recommended: Counter = field(default_factory=Counter)
    reward: float = 0.0
    cutters_replaced: int = 0
    entries: int = 0
    retry: dict[str, Any] | None = None
    stale: dict[str, Any] | None = None

    def as_json(self) -> dict[str, Any]:
        return {
            "tbm_id": self.tbm_id,
            "strokes": self.strokes,
            "first_stroke": self.first_stroke,
            "last_stroke": self.last_stroke,
            "decisions": dict(self.decisions),
            "recommended_source": dict(self.recommended),
            "episode_reward": round(self.reward, 6),
            "cutters_replaced": self.cutters_replaced,
            "entries": self.entries,
            "retry": self.retry,
            "stale": self.stale,
        }


def _call(request: StreamRequest, method: str, path: str, body: dict | None) -> tuple[int, Any]:
    headers = {"Accept": "application/json"}
    data = None
    if body is not None:
        data = json.dumps(body).encode("utf-8")
        headers["Content-Type"] = "application/json"
    if request.api_key:
        headers["X-API-Key"] = request.api_key
    http = urllib.request.Request(
        request.url.rstrip("/") + path, data=data, headers=headers, method=method
    )
    try:
        with urllib.request.urlopen(http, timeout=request.timeout) as reply:
            return reply.status, json.loads(reply.read() or b"null")
    except urllib.error.HTTPError as err:
        try:
            detail = json.loads(err.read() or b"null")
        except json.JSONDecodeError:
            detail = None
        return err.code, detail
    except (urllib.error.URLError, OSError) as err:
        raise StreamError(f"{method} {request.url}{path}: {err}") from None


def _refused(what: str, status: int, detail: Any) -> StreamError:
    text = json.dumps(detail)[:300] if detail is not None else ""
    return StreamError(f"{what}: HTTP {status} {text}".strip())


def stream_machine(request: StreamRequest) -> StreamReport:
    """Bore ``request.strokes`` strokes against the service; raises :class:`StreamError` at the
    first refused stroke or broken contract."""
    site = request.site
    if not 1 <= request.strokes <= site.strokes_per_episode:
        raise StreamError(
            f"--strokes: must be 1 to the site's strokes_per_episode ({site.strokes_per_episode})"
        )
    env = CutterChangingEnv(config=site)
    life, _ = env.reset(seed=request.seed)
    info: dict = {}
    report = StreamReport(tbm_id=request.tbm_id, first_stroke=request.first_stroke)
    for k in range(request.strokes):
        stroke = request.first_stroke + k
        body: dict[str, Any] = {
            "cutter_life": [float(v) for v in life],
            "blocky_broken": [int(i) for i in info.get("blocky_broken", [])],
            "tbm_id": request.tbm_id,
            "stroke": stroke,
        }
        if info:
            body["penetration"] = float(info["penetration"])
            body["thrust"] = float(info["thrust"])
        if request.model:
            body["model"] = request.model
        status, answer = _call(request, "POST", "/recommend", body)
        if status != 200:
            raise _refused(f"POST /recommend stroke {stroke}", status, answer)
        if k == request.retry_at:
            again_status, again = _call(request, "POST", "/recommend", body)
            same = again_status == 200 and again["recommendation_id"] == answer["recommendation_id"]
            report.retry = {"stroke": stroke, "status": again_status, "same_answer": same}
            if not same:
                raise _refused(f"retry of stroke {stroke} did not return the stored answer",
                               again_status, again)
        advised = answer["baseline"] if answer["recommended_source"] == "baseline" else answer
        performed = {"replace": advised["replace"], "move": advised["move"]}
        report.recommended[answer["recommended_source"]] += 1
        if request.feedback:
            decision = {"recommendation_id": answer["recommendation_id"], "decision": "accepted",
                        "operator": request.operator}
            if performed != {"replace": answer["replace"], "move": answer["move"]}:
                decision |= {"decision": "modified", "performed": performed}
            status, stored = _call(request, "POST", "/feedback", decision)
            if status != 201:
                raise _refused(f"POST /feedback stroke {stroke}", status, stored)
            report.decisions[decision["decision"]] += 1
        if k == request.stale_at:
            # A number the ledger never stored where there is one: below the first stroke.
            old = request.first_stroke - 1 if request.first_stroke > 0 else stroke - 1
            stale_status, refusal = _call(request, "POST", "/recommend", {**body, "stroke": old})
            report.stale = {"stroke": old, "status": stale_status}
            if stale_status != 409:
                raise _refused(f"stale stroke {old} after {stroke} was not refused",
                               stale_status, refusal)
        plan = plan_from_json(performed, "the advised plan")
        if plan.replace or plan.moves:
            report.entries += 1
            report.cutters_replaced += len(plan.replace)
        life, reward, _, _, info = env.step_plan(plan)
        report.reward += float(reward)
        report.strokes += 1
        report.last_stroke = stroke
    return report
