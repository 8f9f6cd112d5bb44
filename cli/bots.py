"""Simulated participants that use the public HTTP API exactly as the web page does.

Each bot is a Boltzmann-rational observer of a known model, so analyses have
ground truth: it picks goal g with probability softmax(rationality * u_g), with
the core's utilities (``legibility.observers.goal_utilities``): with
``model="Q-OBS-P"`` u_g = d(s0, g) - d(q, g) (the method's goal inference,
rationality 1 being the model itself); with ``model="Q-OBS-D"``
u_g = -sigma d(q, g). ``model="nearest"`` follows no model of the analysis:
it names the goal nearest to the agent as the crow flies (walls ignored),
ties split evenly - a heuristic population for testing the absolute fit.
With probability ``lapse`` a bot picks uniformly instead. Response times are
log-normal. In stop-when-you-know tasks it stops at the first point where its
belief in one goal reaches ``stop_confidence`` (on a plane, whose motion is continuous, at
the first of ``STOP_SAMPLES`` evenly spaced fractions of the path). A plane task's utilities
are the plane's (V_g, the shortest obstacle-avoiding length, for the grid's d).

A bot keeps every answer until the server acknowledges it and resends it
with the same ``response_id`` after any network error, so a server that is
killed and restarted loses nothing.

Bots are pilot participants unless ``pilot=False``: each joins through a preview link it asks
the admin routes for (so it needs the admin token), as the researcher's own test runs do; the
default export, the payments and the analysis leave pilots out. Nobody can mark themselves a
pilot without that token.
"""

from __future__ import annotations

import asyncio
import json
import math
import random
import re
import ssl
import uuid
from dataclasses import asdict, dataclass, field
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import numpy as np

from legibility.inference import softmax
from legibility.observers import ObserverName
from legibility.workspace import Workspace, cached_workspace
from server.enums import SnippetMode

#: The populations a bot can follow.
BOT_MODELS: tuple[str, ...] = (ObserverName.Q_OBS_P, ObserverName.Q_OBS_D, "nearest")


@dataclass(frozen=True, kw_only=True)
class BotConfig:
    url: str
    """Base URL of the server, e.g. http://127.0.0.1:8000."""
    study: str
    """Study slug."""
    participants: int = 10
    """How many bots join."""
    model: str = ObserverName.Q_OBS_P
    """Observer model the bots follow: Q-OBS-P (goal inference), Q-OBS-D (distance)
    or nearest (a heuristic that no model of the analysis is)."""
    rationality: float = 1.0
    """Inverse temperature of the Boltzmann choice."""
    sigma: float = 0.3
    """Q-OBS-D's sigma."""
    lapse: float = 0.05
    """Probability of a uniformly random guess."""
    rt_median_ms: float = 1500.0
    """Median response time reported (log-normal)."""
    rt_sigma: float = 0.5
    """Log-normal sigma of the response time."""
    time_scale: float = 0.0
    """Real seconds slept per reported second (0: answer at once)."""
    stop_confidence: float = 0.8
    """Stop-when-you-know: stop once a goal reaches this belief."""
    seed: int = 0
    """Bot i draws from random.Random((seed, i))."""
    patience: float = 120.0
    """Seconds a bot keeps retrying while the server is unreachable, and the longest it waits
    out a rate limit (a 429's Retry-After: many bots from one address meet the per-address
    join limit)."""
    max_tasks: int = 100_000
    """Safety bound on the tasks one bot does."""
    confidence: bool = True
    """Report a confidence (1-7) derived from the belief."""
    pilot: bool = True
    """Join as pilot participants, through a preview link (needs ``admin_token``)."""
    admin_token: str | None = field(default=None, repr=False)
    """The server's admin token: what asks for the preview link."""


@dataclass
class BotResult:
    participant_id: str | None = None
    status: str = "started"
    answered: int = 0
    acknowledged: list[str] = field(default_factory=list)
    completion_code: str | None = None
    receipt: str | None = None
    errors: list[str] = field(default_factory=list)
    longest_wait_s: float = 0.0
    """The longest time between a "wait" answer and the next task (before the last task)."""
    longest_wait_streak: int = 0
    """The most "wait" answers in a row before a task."""


def task_workspace(task: dict[str, Any]) -> Workspace[Any]:
    """The workspace a task shows (a grid or a plane), its goals in the task's order."""
    shown = task.get("workspace") or {"kind": "grid", **task["grid"]}
    data = {k: v for k, v in shown.items() if k != "goal_radius"}
    return cached_workspace({**data, "name": "task", "goals": [g["cell"] for g in task["goals"]]})


def goal_beliefs(
    task: dict[str, Any], *, model: str, rationality: float, upto: int | None = None, sigma: float = 0.3,
    fraction: float | None = None,
) -> list[float]:
    """The bot's belief over the displayed goals after the prefix: ``upto`` points of the task's
    path, or (on a plane) the path up to ``fraction`` of its duration. A task lists only the goals
    its participant is shown (a study's ``shown_goals``), so the belief is renormalised over
    those, as the observer who knows them only (``Plane.known``, ``known_environment``)."""
    cells = task["cells"] if upto is None else task["cells"][:upto]
    if model not in (*BOT_MODELS,):
        raise ValueError(f"model: unknown {model!r}; use one of {', '.join(BOT_MODELS)}")
    workspace = task_workspace(task)
    path = workspace.read_path(cells)
    if fraction is not None:
        path = workspace.prefix(path, fraction)
    if model == "nearest":
        here = np.array(workspace.path_json(path)[-1][:2], dtype=float)
        goals = [np.array(g["cell"], dtype=float) for g in task["goals"]]
        distance = np.array([np.hypot(*(g - here)) for g in goals])
        nearest = np.isclose(distance, distance.min(), rtol=1e-12, atol=0)
        shares: list[float] = (nearest / nearest.sum()).tolist()
        return shares
    utilities = workspace.goal_utilities(path, model, sigma=sigma)
    probabilities: list[float] = softmax(utilities, rationality).tolist()
    return probabilities


#: Where a bot on a plane may stop a stop-mode playback: at every 1/STOP_SAMPLES of the path.
STOP_SAMPLES = 50


def _stop(task: dict[str, Any], config: BotConfig) -> dict[str, Any]:
    """Where a stop-mode bot stops: the first point (a grid's cells; a plane's samples) at which a
    goal reaches ``stop_confidence`` of its belief, else the end."""
    def sure(**where: Any) -> bool:
        belief = goal_beliefs(task, model=config.model, rationality=config.rationality, sigma=config.sigma, **where)
        return max(belief) >= config.stop_confidence

    if task_workspace(task).kind == "grid":
        for k in range(2, len(task["cells"]) + 1):
            if sure(upto=k):
                return {"upto": k, "stop_step": k - 1}
        return {"upto": len(task["cells"]), "stop_step": len(task["cells"]) - 1}
    for i in range(1, STOP_SAMPLES + 1):
        if sure(fraction=i / STOP_SAMPLES):
            return {"fraction": i / STOP_SAMPLES, "fraction_shown": i / STOP_SAMPLES}
    return {"fraction": 1.0, "fraction_shown": 1.0}


def choose(task: dict[str, Any], config: BotConfig, *, rng: random.Random) -> dict[str, Any]:
    """The bot's answer to one task (goal position, confidence, paradata)."""
    stop = _stop(task, config) if task["mode"] == SnippetMode.STOP else {}
    belief = goal_beliefs(
        task, model=config.model, rationality=config.rationality, upto=stop.get("upto"), sigma=config.sigma,
        fraction=stop.get("fraction"),
    )  # fmt: skip
    if rng.random() < config.lapse:
        goal = rng.randrange(len(belief))
    else:
        goal = rng.choices(range(len(belief)), weights=belief)[0]
    rt = math.exp(math.log(config.rt_median_ms) + config.rt_sigma * rng.gauss(0, 1))
    answer: dict[str, Any] = {"goal": goal, "response_time_ms": round(rt, 1), "focus_lost": False}
    if task.get("ask_confidence") and config.confidence:
        answer["confidence"] = max(1, min(7, 1 + round(6 * belief[goal])))
    if stop:
        answer.update({k: v for k, v in stop.items() if k in ("stop_step", "fraction_shown")})
        answer["stop_time_ms"] = round(rt, 1)
    return answer


class _Unreachable(Exception):
    pass


#: Said after a certificate the bots do not trust: how to make them trust Caddy's `tls internal` CA.
TLS_HINT = (
    "; to trust a private CA (Caddy's `tls internal`), set SSL_CERT_FILE to its root certificate, "
    "e.g. /var/lib/caddy/.local/share/caddy/pki/authorities/local/root.crt (docs/deployment.md)"
)


def _tls_error(exc: BaseException) -> ssl.SSLError | None:
    """The TLS error under a transport error (a certificate not trusted, https to an http port):
    a set-up mistake that no retry mends."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, ssl.SSLError):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def _retry_after(response: httpx.Response) -> float | None:
    """The seconds a 429 asks to wait (``Retry-After``), if it says."""
    try:
        return max(0.0, float(response.headers["retry-after"])) if response.status_code == 429 else None
    except (KeyError, ValueError):
        return None


class _Refused(Exception):
    pass


async def _call(
    client: httpx.AsyncClient, method: str, path: str, *, patience: float, **kwargs: Any
) -> httpx.Response:
    """One request, retried on connection errors and 5xx for up to ``patience`` seconds, and
    after a 429's ``Retry-After`` (a rate limit) while that wait ends within ``patience``.
    A TLS error ends it at once: a certificate the client does not trust stays untrusted."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + patience
    delay = 0.1
    last = "no answer"
    while True:
        try:
            response = await client.request(method, path, **kwargs)
            wait = _retry_after(response)
            if wait is not None and loop.time() + wait <= deadline:
                await asyncio.sleep(wait)
                continue
            if response.status_code < 500:
                return response
            last = f"{response.status_code} {response.text[:200]}"
        except httpx.TransportError as exc:
            if (tls := _tls_error(exc)) is not None:
                hint = TLS_HINT if isinstance(tls, ssl.SSLCertVerificationError) else ""
                raise _Unreachable(f"{method} {path}: {exc or type(exc).__name__}{hint}") from None
            last = str(exc) or type(exc).__name__
        if loop.time() > deadline:
            raise _Unreachable(f"{method} {path}: the server did not answer for {patience:.0f} s (last: {last})")
        await asyncio.sleep(delay)
        delay = min(delay * 2, 2.0)


async def run_bot(index: int, config: BotConfig, *, client: httpx.AsyncClient) -> BotResult:
    rng = random.Random(f"{config.seed}:{index}")
    # pilot bots have ids of their own: ordinary bots with the same seed are other people
    external = f"{'pilot-' if config.pilot else ''}bot-{config.seed}-{index}-{uuid.UUID(int=rng.getrandbits(128)).hex[:8]}"
    bot = _Bot(index=index, config=config, client=client, rng=rng, external=external)
    try:
        await bot.take_part()
    except _Unreachable as exc:
        bot.result.status = "unreachable"
        bot.result.errors.append(str(exc))
    except _Refused as exc:
        bot.result.status = "refused"
        bot.result.errors.append(str(exc))
    return bot.result


@dataclass(kw_only=True)
class _Bot:
    """One simulated participant's attempt: its platform id, its token, how long it waited."""

    index: int
    config: BotConfig
    client: httpx.AsyncClient
    rng: random.Random
    external: str
    result: BotResult = field(default_factory=BotResult)
    headers: dict[str, str] = field(default_factory=dict)
    waiting_since: float | None = None
    streak: int = 0

    preview: str | None = None
    """The preview token a pilot bot joins with."""

    async def join(self) -> httpx.Response:
        """Join, or (the same SESSION_ID) resume this attempt; a pilot bot through a preview link."""
        study = self.config.study
        if self.config.pilot and self.preview is None:
            self.preview = await self._preview_token()
        body = {"consent": True, "PROLIFIC_PID": self.external, "STUDY_ID": study, "SESSION_ID": f"s{self.index}"}
        return await _call(
            self.client, "POST", f"/api/v1/studies/{study}/participants",
            json={**body, **({"preview": self.preview} if self.preview else {})}, patience=self.config.patience,
        )  # fmt: skip

    async def _preview_token(self) -> str:
        """The token of a preview link of the study (``POST /admin/studies/{slug}/preview``)."""
        got = await _call(
            self.client, "POST", f"/api/v1/admin/studies/{self.config.study}/preview",
            headers={"Authorization": f"Bearer {self.config.admin_token or ''}"}, patience=self.config.patience,
        )  # fmt: skip
        if got.status_code != 200:
            raise _Refused(f"a preview link (bots are pilots; --not-pilot for real ones): {got.status_code} {got.text}")
        token: str = parse_qs(urlsplit(got.json()["url"]).query)["preview"][0]
        return token

    async def take_part(self) -> None:
        """Join, then answer what the server gives until done (or ``max_tasks`` turns)."""
        joined = await self.join()
        if joined.status_code != 200:
            self.result.status = "refused"
            self.result.errors.append(joined.text)
            return
        body = joined.json()
        self.result.participant_id = body["participant_id"]
        self.headers = {"Authorization": f"Bearer {body['token']}"}
        for _ in range(self.config.max_tasks):
            got = await _call(
                self.client, "GET", "/api/v1/participant/task", headers=self.headers, patience=self.config.patience
            )
            if got.status_code == 401:  # the token is not known: resume this attempt by its SESSION_ID
                rejoined = await self.join()
                self.headers = {"Authorization": f"Bearer {rejoined.json()['token']}"}
                continue
            state = got.json()
            self._time_the_wait(state["status"])
            if state["status"] == "wait":
                await asyncio.sleep(min(float(state.get("retry_after", 1.0)), 2.0) * (0.5 + self.rng.random()))
            elif state["status"] == "questionnaire":
                await self._answer_questionnaire(state["questions"])
            elif state["status"] in ("done", "withdrawn"):
                self.result.status = state["status"]
                self.result.completion_code = state.get("completion_code")
                self.result.receipt = state.get("receipt")
                return
            else:
                await self._answer(state["task"])
        self.result.status = "max_tasks"

    def _time_the_wait(self, status: str) -> None:
        """The longest wait for a task, in seconds and in "wait" answers in a row."""
        now = asyncio.get_running_loop().time()
        if status == "task" and self.waiting_since is not None:
            self.result.longest_wait_s = max(self.result.longest_wait_s, now - self.waiting_since)
            self.result.longest_wait_streak = max(self.result.longest_wait_streak, self.streak)
        self.streak = self.streak + 1 if status == "wait" else 0
        if status != "wait":
            self.waiting_since = None
        elif self.waiting_since is None:
            self.waiting_since = now

    async def _answer_questionnaire(self, questions: list[dict[str, Any]]) -> None:
        answers = {q["id"]: (q.get("options") or ["4"])[0] if q["kind"] != "text" else "bot" for q in questions}
        await _call(self.client, "POST", "/api/v1/participant/questionnaire", headers=self.headers,
                    json={"answers": answers}, patience=self.config.patience)  # fmt: skip

    async def _answer(self, task: dict[str, Any]) -> None:
        """A guess as the bot's model would make it, resent until the server acknowledges it."""
        answer = choose(task, self.config, rng=self.rng)
        if self.config.time_scale > 0:
            await asyncio.sleep(answer["response_time_ms"] / 1000 * self.config.time_scale)
        response_id = uuid.UUID(int=self.rng.getrandbits(128)).hex
        sent = await _call(
            self.client, "POST", "/api/v1/participant/responses", headers=self.headers,
            json={"response_id": response_id, "task_id": task["id"], **answer}, patience=self.config.patience,
        )  # fmt: skip
        if sent.status_code == 200:
            self.result.answered += 1
            self.result.acknowledged.append(response_id)
        elif sent.status_code not in (409, 410):  # a lapsed lease: just ask for the next task
            self.result.errors.append(f"{sent.status_code} {sent.text}")


async def run_bots_async(config: BotConfig) -> list[BotResult]:
    limits = httpx.Limits(
        max_connections=max(10, config.participants), max_keepalive_connections=config.participants
    )
    async with httpx.AsyncClient(base_url=config.url, timeout=30.0, limits=limits) as client:
        return list(await asyncio.gather(*(run_bot(i, config, client=client) for i in range(config.participants))))


def run_bots(config: BotConfig) -> list[BotResult]:
    return asyncio.run(run_bots_async(config))


def summary(results: list[BotResult]) -> dict[str, Any]:
    statuses: dict[str, int] = {}
    refusals: dict[str, int] = {}
    for r in results:
        statuses[r.status] = statuses.get(r.status, 0) + 1
        if r.status == "refused" and r.errors:
            reason = _reason(r.errors[0])
            refusals[reason] = refusals.get(reason, 0) + 1
    return {
        "participants": len(results),
        "statuses": statuses,
        "refusals": refusals,
        "unreachable": next((r.errors[0] for r in results if r.status == "unreachable" and r.errors), None),
        "answered": sum(r.answered for r in results),
        "errors": sum(len(r.errors) for r in results),
        "bots": [asdict(r) for r in results],
    }


def _reason(text: str) -> str:
    """Why a join was refused, from the API's error body (``{"error": ..., "message": ...}``)."""
    try:
        body = json.loads(text)
        # a rate limit's "please retry in 37 s" differs from bot to bot: one reason for them all
        return f"{body['error']}: {re.sub(r'; please retry in [0-9]+ s$', '', body['message'])}"
    except (ValueError, TypeError, KeyError):
        return text[:200]
