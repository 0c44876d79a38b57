"""The rule that picks a rig's default temperature, and the confidence it uses: one
definition for the trainer, ``train --help``, ``train``'s summary line and the docs.

The *confidence* of control point i is its own weight at its own position,
softmax(logits(c_i) / T)[i], from the network's logits (before the runtime's lock).

- ``objective="surface"``: the default temperature is the largest T in ``RULE_RANGE``
  at which every control point keeps confidence >= ``--confidence`` (default
  ``DEFAULT_CONFIDENCE["surface"]``); the blend lock then makes each control point reach
  its target exactly at and below that temperature.
- ``objective="paper"``: T = 1; ``--confidence`` (default ``DEFAULT_CONFIDENCE["paper"]``)
  is the early stop: training ends once every control point has that confidence at T = 1.

No torch here (the CLI's ``--help`` imports this module); the bisection itself is
:func:`neuralmls.training.trainer.choose_temperature`.
"""

import numpy as np

# surface: the T rule, chosen out of sample (EVALUATION.md, docs/select_defaults.py: the
# leave-one-category-out selection run on all categories); paper: the early stop
DEFAULT_CONFIDENCE = {"surface": 0.8, "paper": 0.99}
RULE_RANGE = (0.1, 10.0)  # the temperatures the surface rule may choose


def default_confidence(objective):
    """``--confidence``'s default for ``objective`` ("surface" or "paper")."""
    return DEFAULT_CONFIDENCE.get(objective, DEFAULT_CONFIDENCE["paper"])


def defaults_text():
    """'0.8 for the surface objective, 0.99 for the paper objective' (help and docs)."""
    return ", ".join(f"{value:g} for the {objective} objective"
                     for objective, value in DEFAULT_CONFIDENCE.items())


def rule_text(objective, confidence=None):
    """The rule in words, as the rig's training record holds it.

    confidence : the rule's confidence (None: the objective's default)
    """
    c = default_confidence(objective) if confidence is None else confidence
    if objective == "surface":
        lo, hi = RULE_RANGE
        return f"largest T in [{lo:g}, {hi:g}] with self-weight >= {c:g}"
    return f"T = 1 for the paper objective, whose training stops at self-weight >= {c:g}"


def self_weights(logits, temperature):
    """Each control point's weight on itself at ``temperature``.

    logits : (k, k) float, the network at the control points (row i: control point i)
    returns : (k,) float64 = softmax(logits / T) diagonal
    """
    z = np.asarray(logits, dtype=np.float64) / float(temperature)
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return np.diagonal(e) / e.sum(axis=1)


def describe_choice(record, temperature):
    """The summary's words for the rig's default temperature: which rule applied and what
    it chose, with the minimum confidence at that temperature (never a figure that
    contradicts the rule without saying why).

    record : the rig's training record (``TrainResult.record()``)
    temperature : the rig's default temperature
    """
    conf = record.get("default_min_confidence")
    c = record.get("target_confidence")
    at = f"min confidence {conf:.3f} at T = {temperature:g}" if conf is not None else ""
    if record.get("temperature_given"):
        return f"temperature {temperature:g} (given with -t{'; ' + at if at else ''})"
    rule = rule_text(record.get("objective"), c)
    if record.get("objective") == "surface":
        lo, hi = RULE_RANGE
        if record.get("temperature_rule_met") is False:
            why = (f"not met even at T = {lo:g}, the lowest allowed, so it took that (train "
                   "longer: --steps); the lock still makes every control point reach its "
                   "target")
            return f"temperature {temperature:g} (rule: {rule}: {why}; {at})"
        if temperature >= hi:
            return f"temperature {temperature:g} (rule: {rule}: every T in range passes; {at})"
        return f"temperature {temperature:g} (rule: {rule}; {at})"
    if conf is not None and c is not None and conf < c:
        return (f"temperature {temperature:g} (rule: {rule}; {at}: {c:g} not reached in "
                f"{record.get('steps')} steps, raise --steps)")
    return f"temperature {temperature:g} (rule: {rule}; {at})"
