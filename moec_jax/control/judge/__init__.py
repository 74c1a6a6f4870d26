"""The judge F_judge (paper Sec. 3.3, Eq. 8; App. A.3, Eq. 20) and its host callback.

    (psi, Sigma) <- F_judge(C_fail),  psi in {0, 1}

with the paper's convention: **psi = 0 is a planning error** (the system replans),
**psi = 1 a control failure** (targeted control adaptation: expert growth, Sec. 3.3 /
App. A.3).  Sigma is a diagnostic summary used for plan repair; here it is an
integer summary code per world (:data:`SUMMARY_CODES`) plus host-side text kept in
:attr:`JudgeCallback.records`.

Backends (:func:`make_judge`):

* ``"rule"`` (:class:`RuleJudge`, default): deterministic NumPy over the failure
  context.  A failure whose subgoal is infeasible from the state is a planning error:
  a missing ingredient, a pickaxe tier too low for the target block, a station that is
  neither in reach, held, nor craftable, missing smelting fuel, a subgoal that comes
  before the plan step producing what it needs (wrong order), or a subgoal that is not
  executable at all.  Otherwise (the subgoal was feasible and the controller did not
  achieve it) it is a control error.
* ``"llm"`` (:class:`LLMJudge`): an OpenAI-compatible chat endpoint
  (:mod:`moec_jax.infra.llm_client`) at temperature 0 with a fixed prompt enumerating
  planning vs control failure patterns (App. A.3), fed the host-side text description
  of the failure state (:func:`envs.describe.describe`), the subgoal and inventory;
  it expects ``{"psi": 0|1, "summary": "..."}``.  Replies are cached by prompt hash;
  any failure or malformed reply falls back (logged) to the rule judge.

:class:`JudgeCallback` calls a judge from inside a jitted ``lax.scan`` through
``jax.experimental.io_callback``, wrapped in ``lax.cond(failed.any(), ...)`` so that
steps on which no world failed make no host round trip (App. A.3: the judge is
invoked only upon explicit failure signals).  Optionally it also replans the worlds
judged psi = 0 from their current inventory (:func:`moec_jax.scripted.plan_errors.replan`) and
returns their new fixed-shape plans.

Wiring inside the controller's scan body (``N`` worlds, batch level, not under ``vmap``)::

    fp = failure.FailureConfig().params()
    cb = JudgeCallback(make_judge("rule"), sp, log=AttributionLog(), replan=default_replanner)
    ...
    tr_new, failed, reason, _ = jax.vmap(lambda t, s, r: failure.observe(t, s, r, fp, live_t))(
        tr, state, row)                                     # live_t: episode running
    ctx = jax.vmap(lambda s, t, r, rs, p: failure.make_context(s, t, r, rs, sp, p))(
        state, tr, row, reason, ptr)
    out = cb(failed, ctx, states=state, plan=plan, plan_len=plan_len,
             goal=(params.target_tag, params.target_count, params.require_equip),
             memory_size=memory.num_valid(mem))
    plan, plan_len = out.plan, out.plan_len
    ptr = jnp.where(out.replanned, 0, ptr)                  # psi = 0: follow the new plan
    grow = out.psi == PSI_CONTROL                           # psi = 1: growth gate (Eq. 9-10)

(``states`` is only transferred when the judge wants the text description, i.e. the
LLM judge; the rule judge gets the small :class:`FailureContext` alone.)
"""
from envs import content
from moec_jax.control.judge.callback import (  # noqa: F401
    JudgeCallback,
    JudgeOutput,
    JudgeRecord,
    default_replanner,
    llm_replanner,
)
from moec_jax.control.judge.llm import (  # noqa: F401
    JUDGE_PROMPT,
    LLMJudge,
    judge_messages,
    parse_judge_reply,
)
from moec_jax.control.judge.rule import RuleJudge  # noqa: F401
from moec_jax.control.judge.verdicts import (  # noqa: F401
    CODE,
    PLANNING_CODES,
    PSI_CONTROL,
    PSI_NONE,
    PSI_PLANNING,
    SUMMARY_CODES,
    HostContext,
    Judgement,
    host_contexts,
)
from moec_jax.infra.llm_client import ChatClient, LLMConfig

JUDGE_BACKENDS = ("rule", "llm")


def make_judge(backend: str = "rule", *, config: LLMConfig | None = None, **llm_overrides):
    """A judge by name: ``"rule"`` or ``"llm"`` (``config`` or ``MOEC_LLM_*`` env + overrides)."""
    if backend == "rule":
        return RuleJudge()
    if backend == "llm":
        cfg = config if config is not None else LLMConfig.from_env(**llm_overrides)
        return LLMJudge(ChatClient(cfg))
    raise content.unknown_name_error("judge backend", backend, JUDGE_BACKENDS)
