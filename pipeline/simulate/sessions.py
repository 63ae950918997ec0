"""Roll the deployed checkpoints out in the world and turn the rollouts into log records."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

import numpy as np

from pipeline.config import SimulateConfig
from pipeline.simulate.world import (
    ACTIONS,
    CONTEXT_KINDS,
    LANGUAGES,
    LATENCY_PARTS,
    TASK_TYPES,
    WORKFLOWS,
    CodingAssistantWorld,
)

NS = 1_000_000_000


@dataclass(frozen=True)
class StepLog:
    """Every logged decision as columns (one row per step, sessions contiguous, steps ascending)."""

    session: np.ndarray
    step: np.ndarray
    user: np.ndarray
    task: np.ndarray
    checkpoint: np.ndarray
    fatigue: np.ndarray
    context: np.ndarray
    obs: np.ndarray
    action: np.ndarray
    probs: np.ndarray
    terminal: np.ndarray
    timestamp_ns: np.ndarray
    latency_ms: np.ndarray
    delays_s: dict[str, np.ndarray]
    reward: np.ndarray

    def __len__(self) -> int:
        return len(self.step)


def window_start_ns(config: SimulateConfig) -> int:
    """Start of the log window: ``start``, moved on by ``days`` for each loop round."""
    start = int(datetime.fromisoformat(config.start.replace("Z", "+00:00")).timestamp()) * NS
    return start + int(config.round * config.days * 86400 * NS)


def roll_out_sessions(world: CodingAssistantWorld, rng: np.random.Generator) -> StepLog:
    """Simulate ``config.sessions`` sessions in lock-step, each under the checkpoint deployed
    when it started, then apply the log cut-off (truncation) of the configuration."""
    cfg = world.config
    n = cfg.sessions
    window_ns = int(cfg.days * 86400 * NS)
    start_ns = np.sort(rng.integers(0, window_ns, n)) + window_start_ns(cfg)
    policies = world.checkpoints
    count = len(policies)
    checkpoint = np.minimum(((start_ns - window_start_ns(cfg)) * count) // window_ns, count - 1)
    users, tasks = world.sample_initial(n, rng)

    def behaviour(idx: np.ndarray, obs: np.ndarray) -> np.ndarray:
        probs = np.empty((len(idx), len(ACTIONS)))
        for c, policy in enumerate(policies):
            sel = checkpoint[idx] == c
            if sel.any():
                probs[sel] = policy.action_probs(obs[sel])
        return probs

    clock_ns = start_ns.copy()
    cols: dict[str, list[np.ndarray]] = {k: [] for k in StepLog.__dataclass_fields__}
    for step in world.roll_out(users, tasks, behaviour, rng):
        idx, t = step.sessions, step.t
        if t > 0:
            gap = (2.0 + world.params.step_gap_mean_s * rng.standard_exponential(len(idx))) * NS
            clock_ns[idx] += gap.astype(np.int64)
        for name, value in (
            ("session", idx),
            ("step", np.full(len(idx), t)),
            ("user", users[idx]),
            ("task", tasks[idx]),
            ("checkpoint", checkpoint[idx]),
            ("fatigue", step.fatigue),
            ("context", step.contexts),
            ("obs", step.obs),
            ("action", step.actions),
            ("probs", step.probs),
            ("terminal", step.terminal),
            ("timestamp_ns", clock_ns[idx].copy()),
            ("latency_ms", step.draw.latency_ms),
            ("reward", step.draw.reward),
            ("delays_s", step.draw.delays_s),
        ):
            cols[name].append(value)
    flat = {k: np.concatenate(v) for k, v in cols.items() if k != "delays_s"}
    kinds = cols["delays_s"][0].keys()
    flat["delays_s"] = {k: np.concatenate([d[k] for d in cols["delays_s"]]) for k in kinds}
    order = np.lexsort((flat["step"], flat["session"]))
    log = _take(flat, order)
    keep = _truncation_mask(log, cfg.truncation_prob, rng)
    return StepLog(**_take(log, np.flatnonzero(keep)))


def _take(cols: dict, index: np.ndarray) -> dict:
    out = {k: v[index] for k, v in cols.items() if k != "delays_s"}
    out["delays_s"] = {k: v[index] for k, v in cols["delays_s"].items()}
    return out


def _truncation_mask(cols: dict, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Cut a fraction ``prob`` of the sessions (those with ≥ 2 steps) at a uniform step ≥ 1."""
    session, step = cols["session"], cols["step"]
    n_sessions = int(session.max()) + 1 if len(session) else 0
    lengths = np.bincount(session, minlength=n_sessions)
    u = rng.random(n_sessions)
    cut_at = 1 + np.floor(rng.random(n_sessions) * np.maximum(lengths - 1, 1)).astype(np.int64)
    cut = (u < prob) & (lengths >= 2)
    limit = np.where(cut, cut_at, lengths)
    keep = step < limit[session]
    cols["terminal"] = cols["terminal"] & ~cut[session]
    return keep


_SNIPPETS = {
    "python": ("def {f}({a}):", "{v} = {f}({a}", "# {c}", "def test_{f}():", "{v}.{f}("),
    "typescript": (
        "function {f}({a}: string) {{",
        "const {v} = {f}({a}",
        "// {c}",
        "it('{f}', () => {{",
        "{v}.{f}(",
    ),
    "go": (
        "func {f}({a} string) error {{",
        "{v} := {f}({a}",
        "// {c}",
        "func Test{F}(t *testing.T) {{",
        "{v}.{F}(",
    ),
    "rust": (
        "fn {f}({a}: &str) -> Result<()> {{",
        "let {v} = {f}({a}",
        "// {c}",
        "#[test] fn {f}() {{",
        "{v}.{f}(",
    ),
    "java": (
        "public void {f}(String {a}) {{",
        "var {v} = {f}({a}",
        "// {c}",
        "@Test void {f}() {{",
        "{v}.{f}(",
    ),
}
_NAMES = ("parse_config", "load_user", "retry_request", "merge_paths", "render_row", "flush_cache")
_ARGS = ("path", "user_id", "payload", "rows", "timeout", "buf")
_VARS = ("result", "cfg", "resp", "items", "conn", "out")
_COMMENTS = ("handle the empty case", "retry on timeout", "validate input", "close the file")
_SECRETS = (
    "# contact: maria.lopez@example.com",
    'API_KEY = "sk-live-4f9a2c7e1b8d6f3a0e5c"',
    "token: ghp_Q8x1Lm4Zr7Tt2Vv9Ww3Yy6Aa0Bb5Cc",
    "// reviewer: j.smith@corp.example",
)


def context_text(language: str, kind: str, rng_u: float, secret: bool) -> str:
    """A short code context around the cursor for one decision moment."""
    i = int(rng_u * 1e6)
    f, a, v = _NAMES[i % 6], _ARGS[(i // 6) % 6], _VARS[(i // 36) % 6]
    c = _COMMENTS[(i // 216) % 4]
    defs, call, comment, test, method = _SNIPPETS[language]
    fill = {"f": f, "F": f.title().replace("_", ""), "a": a, "v": v, "c": c}
    body = {
        "line_end": defs + "\n    " + v + " = ",
        "mid_line": call,
        "new_block": defs + "\n",
        "comment": comment,
        "test_file": test + "\n    ",
        "after_error": f"error: name '{f}' is not defined\n" + method,
    }[kind].format(**fill)
    if secret:
        body = _SECRETS[i % len(_SECRETS)] + "\n" + body
    return body


def action_text(action: int, language: str, rng_u: float) -> str | None:
    """The completion shown for a shown action; None when silent."""
    if action == 0:
        return None
    i = int(rng_u * 1e6)
    v, a = _VARS[i % 6], _ARGS[(i // 6) % 6]
    return {
        1: f"{v}.strip()",
        2: f"if not {a}:\n    return None\n{v} = load({a})\nreturn {v}",
        3: f"Rename `{a}` to `{a}_checked` and validate it before use ({language}).",
    }[action]


def step_records(world: CodingAssistantWorld, log: StepLog, rng: np.random.Generator):
    """Yield (session_index, step_record, outcome_records) for every logged step."""
    cfg = world.config
    pop = world.population
    n = len(log)
    ids = rng.integers(0, 2**62, cfg.sessions)
    text_u = rng.random((n, 2))
    secret = rng.random(n) < 0.02
    features = log.obs.astype(np.float64).round(6)
    for i in range(n):
        s = int(log.session[i])
        u = int(log.user[i])
        lang = LANGUAGES[pop.language[u]]
        a = int(log.action[i])
        episode_id = f"sess-{int(ids[s]):016x}"
        event_id = f"{episode_id}-{int(log.step[i]):03d}"
        probs = log.probs[i]
        action: dict = {"id": a}
        text = action_text(a, lang, text_u[i, 1])
        if text is not None:
            action["text"] = text
        record: dict = {
            "event_id": event_id,
            "episode_id": episode_id,
            "step": int(log.step[i]),
            "user_id": f"user-{u:06d}",
            "checkpoint": world.checkpoints[int(log.checkpoint[i])].name,
            "timestamp_ns": int(log.timestamp_ns[i]),
            "observation": {
                "features": features[i].tolist(),
                "text": context_text(
                    lang, CONTEXT_KINDS[world.context_kind[log.context[i]]], text_u[i, 0], secret[i]
                ),
            },
            "action": action,
        }
        if cfg.log_propensity:
            record["propensity"] = float(probs[a])
        if cfg.log_action_probs:
            record["action_probs"] = [float(x) for x in probs]
        record["latency_ms"] = {k: float(log.latency_ms[i, j]) for j, k in enumerate(LATENCY_PARTS)}
        record["slices"] = {
            "language": lang,
            "task_type": TASK_TYPES[int(log.task[i])],
            "workflow": WORKFLOWS[pop.workflow[u]],
        }
        record["terminal"] = bool(log.terminal[i])
        outcomes = []
        for kind, delays in log.delays_s.items():
            d = delays[i]
            if d == d:  # not nan
                outcomes.append(
                    {
                        "event_id": event_id,
                        "kind": kind,
                        "value": 1.0,
                        "timestamp_ns": int(log.timestamp_ns[i]) + int(round(d * NS)),
                    }
                )
        yield s, record, outcomes
