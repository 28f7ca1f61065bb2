"""The query selectors by name: one entry each, the one home of everything tpq knows of it.

An entry (:class:`SelectorEntry`) holds the selector's class, what it is called and does in
words, the learner settings it owns (each one's range and meaning; its default is the field of
:class:`core.model.LearnerConfig`) and those of others it reads, and what one selection costs:
its work in policy evaluations and the elements of its largest array. Everything else reads
this registry: the settings' validation (:data:`core.model.SETTING_RANGES`), the bounds of a
session's work and memory (:meth:`~core.model.LearnerConfig.step_work`,
:meth:`~core.model.LearnerConfig.array_sizes`), an experiment's cost accounting
(:func:`app.experiments.tasks.task_work`), the commands' choices, the REST API (``GET
/api/v1/selectors``) and the page.

A new selector is its class (in :mod:`core.selectors` or a module of its own), its entry here,
and its settings as fields of ``LearnerConfig``. This module imports no selector and no
model at run time (:mod:`core.model` reads it while it is being defined).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from core.domains.base import Domain
    from core.model import LearnerConfig

__all__ = ["SettingRange", "StepUnits", "SelectorEntry", "SELECTORS", "SELECTOR_NAMES",
           "SELECTOR_SETTING_RANGES", "selector_entry"]

#: ``(low, high, what it is)`` of a learner setting: the REST API and the CLI refuse values
#: outside it (``LearnerConfig`` itself takes any valid value)
SettingRange = tuple[float, float, str]


@dataclass(frozen=True)
class StepUnits:
    """What a selection's work is counted in (:meth:`core.model.LearnerConfig.step_work`), for
    one learner configuration on one domain, in policy evaluations (A·F multiply-adds).

    - ``fresh``: one step of a fresh rollout of one θ
    - ``ahead``: the looking-ahead continuations of one candidate's runs (0 without that form)
    - ``d_work(n)``: the learner's d of one query under one θ from ``n`` fresh rollouts (the
      two runs' own steps under the surprise model)
    """

    fresh: int
    ahead: int
    d_work: Callable[[int], int]


def _no_work(config: LearnerConfig, domain: Domain, units: StepUnits) -> int:
    return 0


def _no_memory(config: LearnerConfig, rollout_size: int) -> int:
    return 0


@dataclass(frozen=True)
class SelectorEntry:
    """One selector: see the module's docstring.

    - ``cls``: ``"module:Class"``, a class made as ``Class(domain, config)`` whose
      ``select(posterior, rng)`` returns the next :class:`core.model.Query`
    - ``label``: its name in the parts of the work and memory bounds ("QBD's selection")
    - ``title``, ``description``: what the page calls it and says it does
    - ``settings``: the ``LearnerConfig`` fields it owns, with their ranges; ``shared``: those
      it reads that another entry owns
    - ``work(config, domain, units)``: policy evaluations of one selection
    - ``memory(config, rollout_size)``: elements of its largest array, ``rollout_size`` the
      elements of one stored rollout, (K+1)·S
    """

    name: str
    cls: str
    label: str
    title: str
    description: str
    settings: Mapping[str, SettingRange] = field(default_factory=dict)
    shared: tuple[str, ...] = ()
    work: Callable[[LearnerConfig, Domain, StepUnits], int] = _no_work
    memory: Callable[[LearnerConfig, int], int] = _no_memory

    @property
    def reads(self) -> tuple[str, ...]:
        """Every ``LearnerConfig`` field it reads: its own settings, then the shared ones."""
        return (*self.settings, *self.shared)

    @property
    def work_part(self) -> str:
        """Its key in :meth:`core.model.LearnerConfig.step_work`."""
        return f"{self.label}'s selection"

    @property
    def memory_part(self) -> str:
        """Its key in :meth:`core.model.LearnerConfig.array_sizes`."""
        return f"{self.label}'s rollouts"


def _random_work(config: LearnerConfig, domain: Domain, units: StepUnits) -> int:
    return 2 * domain.K * units.fresh  # one run of each of two prior draws


def _random_memory(config: LearnerConfig, rollout_size: int) -> int:
    return 2 * rollout_size


def _qbd_work(config: LearnerConfig, domain: Domain, units: StepUnits) -> int:
    return config.n_candidates * 2 * config.qbd_rollouts * domain.K * units.fresh


def _qbd_memory(config: LearnerConfig, rollout_size: int) -> int:
    return config.n_candidates * 2 * config.qbd_rollouts * rollout_size


def _ebc_work(config: LearnerConfig, domain: Domain, units: StepUnits) -> int:
    return config.n_candidates * (config.ebc_samples * units.d_work(config.ebc_rollouts)
                                  + units.ahead)


def _ebc_memory(config: LearnerConfig, rollout_size: int) -> int:
    return config.n_candidates * config.ebc_samples * config.ebc_rollouts * rollout_size


def _bald_work(config: LearnerConfig, domain: Domain, units: StepUnits) -> int:
    return config.bald_candidates * (config.ebc_samples * units.d_work(config.ebc_rollouts)
                                     + units.ahead)


def _bald_memory(config: LearnerConfig, rollout_size: int) -> int:
    return config.bald_candidates * config.ebc_samples * config.ebc_rollouts * rollout_size


#: every selector, in the order they are listed
SELECTORS: dict[str, SelectorEntry] = {e.name: e for e in (
    SelectorEntry(
        "random", "core.selectors:RandomSelector", "Random", "Random",
        "Runs of two policies drawn from the prior, at random start states.",
        work=_random_work, memory=_random_memory),
    SelectorEntry(
        "qbd", "core.selectors:QBDSelector", "QBD", "Disagreement",
        "The pair of runs from the policies the current beliefs disagree on most.",
        settings={
            "n_candidates": (1, 2000, "candidate start states of QBD and EBC"),
            "qbd_rollouts": (1, 256, "rollout pairs per candidate for QBD's disagreement"),
        },
        work=_qbd_work, memory=_qbd_memory),
    SelectorEntry(
        "ebc", "core.selectors:EBCSelector", "EBC", "Expected belief change",
        "The pair whose answer is expected to change the beliefs most (slower to prepare).",
        settings={
            "ebc_samples": (1, 1024, "posterior samples for EBC's P(y|q,θ)"),
            "ebc_rollouts": (1, 64, "rollouts per sample for EBC"),
            "select_model_weight": (0.0, 100.0, "EBC and BALD: weight of the information an "
                                    "answer carries about which model the person follows "
                                    "(0: none)"),
        },
        shared=("n_candidates",), work=_ebc_work, memory=_ebc_memory),
    SelectorEntry(
        "bald", "core.selectors:BALDSelector", "BALD", "Most informative",
        "The pair whose answer tells the most about the policy you want (the mutual "
        "information; searches five times more pairs).",
        settings={
            "bald_candidates": (1, 2000, "candidate queries BALD scores"),
            "bald_screen": (1, 64, "starts BALD screens per candidate for the draws' "
                                   "disagreement about the first action (1: none)"),
            "bald_split_pairs": (0, 1, "BALD pairs draws that act differently at the start "
                                       "(false: uniform pairs)"),
        },
        shared=("ebc_samples", "ebc_rollouts", "select_model_weight"), work=_bald_work,
        memory=_bald_memory),
)}

SELECTOR_NAMES: tuple[str, ...] = tuple(SELECTORS)

#: the range of every setting a selector owns (:data:`core.model.SETTING_RANGES` holds them)
SELECTOR_SETTING_RANGES: dict[str, SettingRange] = {
    name: r for e in SELECTORS.values() for name, r in e.settings.items()}


def selector_entry(name: str) -> SelectorEntry:
    """The entry of the selector called ``name``, else ``ValueError`` naming the known ones."""
    try:
        return SELECTORS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown selector {name!r}; known selectors: {', '.join(SELECTORS)}") from None
