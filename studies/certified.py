r"""The filters on a barrier retrained on the verifier's counterexamples, beside today's.

Every filter of Table 1 collides on a barrier no one has shown valid: the verifier
(:mod:`solvers.certify`) refutes R1 (h < 0 on the collision set) and R3 (an admissible
input wherever h >= 0) of the ablation's barriers. This study retrains each racecar's
barrier on the verifier's counterexamples and undecided boxes, round after round, until
both conditions are certified on the demonstrations' domain or the rounds run out
(:func:`cbfirl.barrier.certified.certified_training`, a node of its own:
:class:`CertifiedBarrierSpec`); beside it, a barrier shaped for validity: the learned
barrier's network fitted to a braking-distance CBF and verified (:class:`ReferenceBarrierSpec`).
It puts the ablation's AIRL runs behind the QP filter and the predictive filter on each of
the three, under the certificate's obstacle model (constant velocity), on the same seeds and
the same scenarios, so that each comparison is paired (:mod:`studies.stats`); the study's
claims, that a barrier's filter collides less than on the learned barrier and that it
costs success, are tested with Holm's correction over the study (:mod:`studies.claims`).

    python -m studies.certified --profile smoke     # racecar-8, 2 seeds, tiny budgets
    python -m studies.certified                     # racecar-8 and racecar-16, 10 seeds

Only robots whose pair the verifier takes (linear, the racecars') have a certified
barrier: another env is refused before any work. Outputs (under ``--out``):
``results/certified.{csv,json,md}``, every episode (``results/certified.episodes.csv.gz``)
and the claims (``results/certified.claims.csv``).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import ClassVar

import pandas as pd
import torch

from cbfirl.barrier import BarrierConfig, load_barrier, make_barrier, satisfaction, save_barrier
from cbfirl.barrier.certified import (
    CertifyConfig,
    ReferenceConfig,
    certificate,
    certified_training,
    reference_barrier,
    round_row,
)
from cbfirl.barrier.pair import pair_dynamics
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import get_setting, make_env, squared_distances
from cbfirl.io import write_text_atomic
from cbfirl.policies import policy_factory
from cbfirl.rollout import initial_states, rollout
from cbfirl.train import PROFILES as TRAIN_PROFILES
from solvers.config import UsageError
from solvers.predictive_filter import PredictiveConfig
from solvers.qp_filter import FilterConfig
from studies.claims import Claim, evaluate_available, write_claims
from studies.claims import markdown as claims_markdown
from studies.command import every_node, own_study_main, register_study, run_own_study
from studies.episodes import interval_columns, rows_frame, write_episodes
from studies.keys import CERTIFY_REVISION, key_content
from studies.methods import METHODS
from studies.nodes import (
    FilteredSpec,
    Node,
    airl_node,
    barrier_node,
    data_node,
    reported_evaluation,
    run_evaluation,
)
from studies.profiles import SMOKE_PREDICTIVE, StudyProfile, reported_episodes
from studies.report import provenance

FILTERED = ("airl+qp", "airl+predictive")
"""The filtered methods put on every barrier."""
BARRIERS = ("learned", "certified", "braking")
"""The barrier column: the ablation's, the one retrained on the counterexamples, and the
learned barrier's network fitted to the capped braking barrier (:class:`ReferenceBarrierSpec`)."""
MODEL = "constant-velocity"
"""The filters' obstacle model: the certificate's (R3 with the obstacle's velocity held)."""


def _data_and_barrier(train_profile: str, node: Node, deps: dict[str, Path]):
    """A barrier node's demonstrations and the barrier it starts from (its dependency's)."""
    episodes = TRAIN_PROFILES[train_profile].data_episodes
    data = load_or_generate(DataConfig(env=node.env, episodes=episodes))
    return data, load_barrier(deps["barrier"] / "barrier.pt", env=node.env)[0]


@dataclass(frozen=True)
class CertifiedBarrierSpec:
    """A barrier node retrained on the verifier's counterexamples from a barrier node.

    Its kind is a barrier's, so that every node that reads a barrier (a filtered method's)
    takes it as it takes the ablation's.
    """

    kind: ClassVar[str] = "barrier"
    train_profile: str
    """The :mod:`cbfirl.train` profile of its data node."""
    barrier: BarrierConfig
    """The config the barrier it starts from was trained with (its margin and batch)."""
    certify: CertifyConfig
    """The certificate's domain and search, and the rounds of retraining."""

    def content(self) -> dict:
        """The key content: the training profile, the barrier's config, the rounds'.

        And the verifier's and retraining's revision (:data:`studies.keys.CERTIFY_REVISION`):
        what the rounds find depends on them.
        """
        return {"train_profile": self.train_profile, "barrier": key_content(self.barrier),
                "certify": key_content(self.certify), "verifier": CERTIFY_REVISION}  # fmt: skip

    def artefact(self, node: Node, folder: Path) -> Path:
        """The sealed retrained barrier."""
        return folder / "barrier.pt"

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Verify and retrain round after round; the rounds and the held-out R1 and R2'."""
        data, start = _data_and_barrier(self.train_profile, node, deps)
        barrier, rounds = certified_training(
            make_env(node.env).system, data, start, self.certify, margin=self.barrier.margin,
            batch_size=self.barrier.batch_size, seed=self.barrier.seed,
        )  # fmt: skip
        heldout = satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)
        save_barrier(barrier, folder / "barrier.pt", env=node.env,
                     extra={"heldout": heldout, "rounds": rounds})  # fmt: skip
        return {"heldout": heldout, "rounds": rounds}


@dataclass(frozen=True)
class ReferenceBarrierSpec:
    """A barrier node: the learned barrier's network fitted to a valid CBF, then verified.

    The braking barrier of :class:`cbfirl.barrier.certified.ReferenceConfig`, fitted in the
    learned barrier's form (the same features, widths and scales: every filter reads it as
    it reads the learned one) on the certificate's domain; its certificate is one round.
    """

    kind: ClassVar[str] = "barrier"
    train_profile: str
    """The :mod:`cbfirl.train` profile of its data node."""
    barrier: BarrierConfig
    """The learned barrier's config (its form)."""
    reference: ReferenceConfig
    """The braking barrier fitted, and the fit."""
    certify: CertifyConfig
    """The certificate's domain and search."""

    def content(self) -> dict:
        """The key content: the profile, the form, the barrier fitted, the verifier's."""
        return {"train_profile": self.train_profile, "barrier": key_content(self.barrier),
                "reference": key_content(self.reference), "certify": key_content(self.certify),
                "verifier": CERTIFY_REVISION}  # fmt: skip

    def artefact(self, node: Node, folder: Path) -> Path:
        """The sealed fitted barrier."""
        return folder / "barrier.pt"

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Fit, verify R1 and R3 once; the round's row and the fit's loss."""
        data, form = _data_and_barrier(self.train_profile, node, deps)
        system = make_env(node.env).system
        t0 = time.perf_counter()
        barrier, loss = reference_barrier(system, data, form, self.reference,
                                          margin=self.certify.margin, seed=self.barrier.seed)
        fit_seconds, t0 = time.perf_counter() - t0, time.perf_counter()
        results = certificate(system, data, barrier, self.certify)
        row = round_row(0, barrier, data, results, time.perf_counter() - t0)
        rounds = [row | {"fit_loss": loss, "fit_seconds": fit_seconds}]
        heldout = {k: row[k] for k in ("r1_safe", "r2_dangerous")}
        save_barrier(barrier, folder / "barrier.pt", env=node.env,
                     extra={"heldout": heldout, "rounds": rounds})  # fmt: skip
        return {"heldout": heldout, "rounds": rounds}


BARRIER_OF = {CertifiedBarrierSpec: "certified", ReferenceBarrierSpec: "braking"}
"""The barrier column of the nodes that make a barrier of their own."""

CAUSES = ("outside", "infeasible", "feasible")
"""What precedes a contact, at the state before it, for the pair that comes into contact:
``outside``, the pair's h < 0 already (the agent had left the safe set); ``infeasible``,
h >= 0 but the filter found no input that keeps its conditions (it took the slack: several
obstacles at once, or the input bounds); ``feasible``, h >= 0 and an input keeping every
condition, which the step still took into contact (the discrete step against the
continuous condition, or a barrier that is not valid there)."""
LEFT = ("never_safe", "left_infeasible", "left_feasible")
"""Of the ``outside`` contacts, how the pair left the safe set: ``never_safe``, h < 0 at
every step before (the episode began outside); else at the last step with h >= 0 the
filter had no admissible input (``left_infeasible``) or had one (``left_feasible``: where
a valid barrier's condition, kept, cannot let h fall below 0 but by the discrete step)."""


@dataclass(frozen=True)
class ContactSpec:
    """What precedes each contact of a filtered method's evaluation episodes (:data:`CAUSES`).

    The episodes of its filtered node replayed with the filter's report kept at every step;
    per contact (an obstacle coming into contact) the pair's h before it and at it.
    """

    kind: ClassVar[str] = "contacts"
    of: FilteredSpec
    """The filtered method whose episodes it replays (its node's spec)."""

    @property
    def train_profile(self) -> str:
        """The training profile of the run it filters."""
        return self.of.evaluation.train_profile

    def content(self) -> dict:
        """The key content: the method, its filter's config, its episodes, what it counts."""
        of = self.of
        return {"method": of.method, "filter": of.filter, "config": key_content(of.config),
                **asdict(of.evaluation), "counts": "left"}  # fmt: skip

    def artefact(self, node: Node, folder: Path) -> None:
        """None: it leaves only its counts."""
        return None

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Replay the episodes; count each contact by its cause."""
        barrier, _ = load_barrier(deps["barrier"] / "barrier.pt", env=node.env)
        make = policy_factory(str(deps[self.of.policy]), barrier=barrier,
                              filter_config=self.of.config)  # fmt: skip
        e = self.of.evaluation
        env = make_env(node.env, num_envs=e.episodes)
        filtered, feasible = make(env), []

        def policy(x: torch.Tensor) -> torch.Tensor:
            u, info = filtered.filter(x, filtered.policy(x))
            feasible.append(torch.as_tensor(info["feasible"]))
            return u

        states = rollout(env, policy, initial_states(node.env, e.episodes, e.eval_seed),
                         record=True).states  # fmt: skip
        z = env.system.bodies(states)  # [T + 1, B, 1 + N, body]
        with torch.no_grad():
            h = barrier.pairs(z[..., :1, :].expand_as(z[..., 1:, :]), z[..., 1:, :])
        contact = squared_distances(env.system, states) < env.setting.collision_radius**2
        counts = dict.fromkeys((*CAUSES, *LEFT), 0) | {"safe_in_contact": 0}
        for t, b, k in (contact[1:] & ~contact[:-1]).nonzero().tolist():  # contact at t + 1
            cause = "outside" if h[t, b, k] < 0 else "feasible" if feasible[t][b] else "infeasible"
            counts[cause] += 1
            counts["safe_in_contact"] += int(h[t + 1, b, k] >= 0)  # R1 broken there
            if cause == "outside":
                inside = (h[: t + 1, b, k] >= 0).nonzero()
                s = int(inside[-1]) if len(inside) else None  # the last step with h >= 0
                counts["never_safe" if s is None else
                       "left_feasible" if feasible[s][b] else "left_infeasible"] += 1  # fmt: skip
        return counts | {"contacts": sum(counts[c] for c in CAUSES)}


@dataclass(frozen=True)
class CertifiedProfile(StudyProfile):
    """A study profile (:class:`studies.profiles.StudyProfile`) with its rounds of retraining."""

    certify: CertifyConfig = field(default_factory=lambda: CertifyConfig(rounds=10))
    """The verifier and the retraining: 10 rounds, the measured runs' (docs/experiments.md)."""
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    """The braking barrier fitted as the reference barrier."""
    filter: FilterConfig = field(default_factory=lambda: FilterConfig(obstacle_model=MODEL))
    """The QP filter, under the certificate's obstacle model."""
    predictive: PredictiveConfig = field(
        default_factory=lambda: PredictiveConfig(obstacle_model=MODEL))
    """The predictive filter, under the certificate's obstacle model."""


PROFILES = {
    "paper": CertifiedProfile(out="."),
    "smoke": CertifiedProfile(
        train_profile="smoke", seeds=2, episodes=20,
        predictive=replace(SMOKE_PREDICTIVE, obstacle_model=MODEL), out="runs/certified-smoke",
        certify=CertifyConfig(rounds=1, boxes=5_000, steps=50, points=512),
        reference=ReferenceConfig(steps=200),
    ),  # fmt: skip
}
ENVS = {"paper": ("racecar-8", "racecar-16"), "smoke": ("racecar-8",)}
"""The envs of each profile: the robots the verifier takes (the racecars')."""


def check_envs(envs: Sequence[str]) -> None:
    """Refuse, before any work, an env whose pair the verifier does not take."""
    for env in envs:
        system = make_env(env).system
        try:
            pair_dynamics(system, make_barrier(system, get_setting(env).collision_radius,
                                               BarrierConfig()))  # fmt: skip
        except UsageError as e:
            why = str(e).removeprefix("--certify: ")
            raise UsageError(f"--envs: {env} has no certified barrier: {why}") from e


def build_nodes(profile: CertifiedProfile, envs: list[str], seeds: list[int]):
    """The study's nodes, and its cells as rows (env, barrier, method, seed, node).

    Every cell filters the ablation's AIRL runs on the reported episodes; each cell's
    contacts are attributed by a node of its own (:class:`ContactSpec`, :func:`causes`).
    """
    train = TRAIN_PROFILES[profile.train_profile]
    evaluation, reported = run_evaluation(profile), reported_evaluation(profile)
    nodes, rows = [], []
    for env in envs:
        data = data_node(profile, env)
        learned = barrier_node(data, train.barrier)
        spec = CertifiedBarrierSpec(profile.train_profile, train.barrier, profile.certify)
        certified = Node(spec, env, deps=(data, learned))
        braking = Node(ReferenceBarrierSpec(profile.train_profile, train.barrier,
                                            profile.reference, profile.certify),
                       env, deps=(data, learned))  # fmt: skip
        nodes += [data, learned, certified, braking]
        for seed in seeds:
            airl = airl_node(evaluation, train.airl, data, seed)
            nodes.append(airl)
            for name in FILTERED:
                method = METHODS[name]
                for kind, barrier in zip(BARRIERS, (learned, certified, braking), strict=True):
                    node = method.node_for(method.config(profile), reported, airl, barrier)
                    why = Node(ContactSpec(node.spec), env, seed, deps=(airl, barrier))
                    nodes += [node, why]
                    rows.append((env, kind, name, seed, node))
    return list(dict.fromkeys(nodes)), rows


def episodes(rows, results, eval_seed: int) -> pd.DataFrame:
    """Every episode of every cell (:mod:`studies.episodes`), in the order of ``rows``."""
    return rows_frame(("env", "barrier", "method", "seed"), rows, results, eval_seed=eval_seed)


def cells(table: pd.DataFrame) -> pd.DataFrame:
    """Each cell's means with 95% intervals of a new run on new scenarios (NaN: one seed)."""
    out = []
    for (env, kind, method), cell in table.groupby(["env", "barrier", "method"], sort=False):
        row = {"env": env, "barrier": kind, "method": method, "seeds": cell.seed.nunique()}
        for outcome in ("success", "contacts"):
            row |= interval_columns(cell, outcome, outcome, outcome)
        out.append(row)
    return pd.DataFrame(out)


def claims(envs: Sequence[str]) -> list[Claim]:
    """Per env, filter and barrier beside the learned one: what its filter changes.

    Collides less, and succeeds less; ids ``certified.METHOD-...`` for the retrained
    barrier (as before), ``certified.braking-METHOD-...`` for the fitted braking barrier.
    """
    out = []
    for env in envs:
        for method in FILTERED:
            label = METHODS[method].label
            for kind, name, what in (("certified", "", "the retrained barrier"),
                                     ("braking", "braking-", "the fitted braking barrier")):
                a, b = f"{method}@{kind}", f"{method}@learned"
                out += [
                    Claim(f"certified.{name}{method}-fewer-collisions.{env}",
                          f"{label} on {what} collides less than on the learned one",
                          env, a, b, "contacts", "less"),
                    Claim(f"certified.{name}{method}-costs-success.{env}",
                          f"{label} on {what} succeeds less than on the learned one",
                          env, a, b, "success", "less"),
                ]  # fmt: skip
    return out


def computed_claims(table: pd.DataFrame) -> pd.DataFrame:
    """:func:`claims` on the table (cells named ``METHOD@BARRIER``), Holm over all."""
    named = table.assign(cell=table.method + "@" + table.barrier)
    return evaluate_available(claims(list(dict.fromkeys(table.env))), named, column="cell")


def causes(nodes, results) -> pd.DataFrame:
    """Each cell's contacts by cause (:data:`CAUSES`), summed over its seeds, with shares."""
    out = []
    for n in nodes:
        if isinstance(n.spec, ContactSpec):
            kind = BARRIER_OF.get(type(n.deps[1].spec), "learned")
            out.append({"env": n.env, "barrier": kind, "method": n.spec.of.method, **results[n]})
    columns = ["contacts", *CAUSES, *LEFT, "safe_in_contact"]
    if not out:
        return pd.DataFrame(columns=["env", "barrier", "method", *columns])
    return pd.DataFrame(out).groupby(["env", "barrier", "method"], sort=False)[columns].sum() \
        .reset_index()  # fmt: skip


def rounds(nodes, results) -> pd.DataFrame:
    """Each retrained or fitted barrier's rounds: verdicts, shares, held-out rates, times.

    The fitted barrier's certificate is its one round.
    """
    out = []
    for node in nodes:
        if type(node.spec) in BARRIER_OF:
            kind = BARRIER_OF[type(node.spec)]
            out += [{"env": node.env, "barrier": kind, **r} for r in results[node]["rounds"]]
    return pd.DataFrame(out)


def markdown(c: pd.DataFrame, r: pd.DataFrame, why: pd.DataFrame, claimed: pd.DataFrame,
             episodes: int, seeds: int) -> str:  # fmt: skip
    """The rounds of each barrier, the cells, what precedes their contacts, the claims."""
    lines = ["# The filters on a barrier retrained on the verifier's counterexamples", ""]
    lines += ["## The rounds (R1: h < 0 on contact; R3: an admissible input where h >= 0)", ""]
    lines += ["| env | barrier | round | R1 | R1 certified | R3 | R3 certified | held-out R1 "
              "| held-out R2' | safe set | verified in |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for x in r.itertuples():
        lines.append(
            f"| {x.env} | {x.barrier} | {x.round} | {x.R1_verdict} | {x.R1_certified_share:.1%} | "
            f"{x.R3_verdict} | {x.R3_certified_share:.1%} | {x.r1_safe:.4f} | "
            f"{x.r2_dangerous:.4f} | {x.safe_set_share:.3f} | {x.verify_seconds:.0f} s |"
        )
    lines += ["", f"## The filters ({seeds} seeds x the same {episodes} scenarios; 95% "
              "intervals of a new run on new scenarios)", ""]  # fmt: skip
    lines += ["| env | method | barrier | success | collisions / episode |",
              "| --- | --- | --- | --- | --- |"]  # fmt: skip
    for x in c.itertuples():
        lines.append(
            f"| {x.env} | {METHODS[x.method].label} | {x.barrier} | {x.success:.3f} "
            f"[{x.success_lo:.3f}, {x.success_hi:.3f}] | {x.contacts:.3f} [{x.contacts_lo:.3f}, "
            f"{x.contacts_hi:.3f}] |"
        )
    lines += ["", "## What precedes each contact (the pair that comes into contact, the state "
              "before it; every seed)", ""]  # fmt: skip
    lines += ["| env | method | barrier | contacts | h < 0 already | of them: never safe "
              "| left with no admissible input | left with one | no admissible input "
              "| an admissible input | h >= 0 in contact |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for x in why.itertuples():
        shares = [f"{n} ({n / x.contacts:.0%})" if x.contacts else "0"
                  for n in (x.outside, x.never_safe, x.left_infeasible, x.left_feasible,
                            x.infeasible, x.feasible, x.safe_in_contact)]  # fmt: skip
        lines.append(f"| {x.env} | {METHODS[x.method].label} | {x.barrier} | {x.contacts} | "
                     + " | ".join(shares) + " |")  # fmt: skip
    if len(claimed):
        lines += ["", "## The claims (paired on seeds and scenarios, Holm over the study)", ""]
        lines += [claims_markdown(claimed)]
    return "\n".join(lines)


def reachable(profile: str, envs: Sequence[str] | None = None) -> list:
    """Every node of the study on profile ``profile`` (:mod:`studies.cache` keeps them)."""
    return every_node(PROFILES, build_nodes, profile, envs or ENVS[profile])


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    return own_study_main(
        argv,
        prog="python -m studies.certified",
        description="Retrain each racecar's barrier on the verifier's counterexamples "
        "(python -m cbfirl.barrier --certify's rounds, 10 on the paper profile), put the "
        "ablation's AIRL runs behind the QP and the predictive filter on it and on the "
        "learned barrier, on the same seeds and scenarios, and write the rounds, every "
        "cell's interval and the paired claims (results/certified.*). Runs are cached with "
        "the ablation's and reused from it.",
        profiles=PROFILES,
        envs=ENVS,
        run=_run,
    )


def _run(args) -> int:
    if args.envs:
        check_envs(args.envs.split(","))
    study = run_own_study(args, PROFILES, ENVS, build_nodes, "certified")
    profile, out, results = study.profile, study.out, study.results
    table = episodes(study.rows, results, profile.eval_seed)
    c, r, claimed = cells(table), rounds(study.nodes, results), computed_claims(table)
    meta = provenance(profile, args.profile, study.nodes, results, study.seconds, len(study.ran))
    meta["envs"], meta["seeds"] = study.envs, study.seeds
    meta["certify"] = asdict(profile.certify)
    meta["rounds"] = json.loads(r.to_json(orient="records"))
    why = causes(study.nodes, results)
    meta["causes"] = json.loads(why.to_json(orient="records"))
    md = markdown(c, r, why, claimed, reported_episodes(profile), len(study.seeds))
    runs = pd.DataFrame([{"env": e, "barrier": k, "method": m, "seed": s,
                          "success_rate": results[n]["success_rate"],
                          "collisions_per_episode": results[n]["collisions_per_episode"]}
                         for e, k, m, s, n in study.rows])  # fmt: skip
    write_text_atomic(out / "results/certified.csv", runs.to_csv(index=False, float_format="%.6g"))
    write_episodes(out / "results/certified.episodes.csv.gz", table)
    write_claims(out / "results/certified.claims.csv", claimed)
    write_text_atomic(out / "results/certified.json", json.dumps(meta, indent=1) + "\n")
    write_text_atomic(out / "results/certified.md", md + "\n")
    print(md)
    print(study.summary())
    return 0


register_study("certified", PROFILES, reachable)

if __name__ == "__main__":
    sys.exit(main())
