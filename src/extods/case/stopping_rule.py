"""Which stopping rule a run uses: the method's own, unless the config names one (issue 19 item 6).

Every coordination method has its own stopping rule (``METHOD_STOPPING``): the robust ADMM methods stop per
physical quantity (``physical``), the ``paper`` method by the paper's max-norm rule. A config's
``[admm] stopping`` is explicit and wins over any method, also one chosen with ``--admm``; a config that
leaves it out gets the rule of the method in force, so ``--admm adaptive-accelerated`` on a config whose
``method = "paper"`` stops by the physical rule, not by the paper's. ``resolve_stopping_rule`` is the one
place that decides; another algorithm (``--algorithm``) calls it with its own method name and rule. Every
run prints ``StoppingRule.line()`` before it starts and writes ``summary_keys()`` into its summary.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

StoppingName = Literal["paper", "physical"]

#: each ADMM method's own stopping rule, in force unless the config's ``[admm] stopping`` names one
METHOD_STOPPING: dict[str, StoppingName] = {
    "plain": "physical",
    "adaptive": "physical",
    "accelerated": "physical",
    "adaptive-accelerated": "physical",
    "paper": "paper",
}

#: what each rule stops on, for the line a run prints
RULE_MEANING: dict[str, str] = {
    "paper": "max-norm residuals below epsilon, in pu",
    "physical": "per quantity: w in pu^2, P in kW, Q in kvar",
    "aladin": "every entry's |gamma - tau| and change of tau within [aladin] eps_abs_w (pu^2) and eps_abs_kw (kW)",
}


@dataclass(frozen=True)
class StoppingRule:
    """The rule in force (``rule``), the method it runs with, and whether the config named it."""

    rule: str
    method: str
    method_rule: str  # the method's own rule (equal to ``rule`` unless the config named another)
    from_config: bool
    setting: str = "[admm] stopping"  # the config setting that names a rule explicitly

    @property
    def set_by(self) -> str:
        """``config`` (the config's explicit setting) or ``method`` (the method's own rule)."""
        return "config" if self.from_config else "method"

    def line(self) -> str:
        """One line for the start of a run: the rule, what it means and who chose it."""
        meaning = RULE_MEANING.get(self.rule)
        what = f"{self.rule} ({meaning})" if meaning else self.rule
        if not self.from_config:
            return f"stopping rule: {what}, the {self.method} method's own"
        other = "" if self.method_rule == self.rule else f" (the {self.method} method's own is {self.method_rule})"
        return f"stopping rule: {what}, set by the config's {self.setting}{other}"

    def summary_keys(self) -> dict[str, str]:
        """summary.json's ``stopping_rule`` and ``stopping_rule_set_by``."""
        return {"stopping_rule": self.rule, "stopping_rule_set_by": self.set_by}


def resolve_stopping_rule(method: str, *, explicit: str | None, own: str | None = None,
                          setting: str = "[admm] stopping") -> StoppingRule:
    """The stopping rule of a run with ``method``: ``explicit`` (what the config's ``setting`` names) if given,
    else the method's own (``own``, or ``METHOD_STOPPING[method]`` for an ADMM method)."""
    method_rule = own if own is not None else METHOD_STOPPING[method]
    if explicit is None:
        return StoppingRule(method_rule, method, method_rule, from_config=False, setting=setting)
    return StoppingRule(explicit, method, method_rule, from_config=True, setting=setting)
