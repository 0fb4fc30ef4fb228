"""The twin's estimate as the wire's FaultEstimate: one function, for the estimator and for
offline analysis, so a log judged offline reads as the live fleet would have published it;
and the fields of it the alert rules read, for many estimates as columns."""

from types import SimpleNamespace

import numpy as np

from schemas.messages import FaultEstimate
from services.twin.isolation import split_losses
from services.twin.straightline import VECTOR


def fault_estimate(
    vessel: str,
    t_s: float,
    model: str,
    status: str,
    loss,
    loss_std,
    excited,
    excitation,
    judged: bool = True,
    **context,
) -> FaultEstimate:
    """``loss``, ``loss_std``, ``excited`` and ``excitation`` are (port, stbd) pairs. Before a
    vessel is ``judged`` (its hull still being learned) the estimate is warming up and excites
    nothing. ``context`` is the rest of FaultEstimate's fields (state, theta_a, hull, worker...)."""
    split = split_losses(loss[0], loss[1])
    return FaultEstimate(
        t_s=t_s,
        vessel=vessel,
        model=model,
        status=status if judged else "warming_up",
        port_loss=loss[0],
        stbd_loss=loss[1],
        port_loss_std=loss_std[0],
        stbd_loss_std=loss_std[1],
        common_loss=split.common,
        port_one_sided=split.port,
        stbd_one_sided=split.stbd,
        port_excited=bool(excited[0]) and judged,
        stbd_excited=bool(excited[1]) and judged,
        port_excitation=excitation[0],
        stbd_excitation=excitation[1],
        **context,
    )


def estimate_columns(t_s, status, loss, excited, judged) -> SimpleNamespace:
    """What ``fault_estimate`` would make of each row, as columns, for the fields the alert
    rules read (``services.alerting.rule.rule_input``): ``status`` (k,) names, ``loss`` and
    ``excited`` (k, 2) pairs, ``judged`` (k,)."""
    split = split_losses(loss[:, 0], loss[:, 1], VECTOR)
    return SimpleNamespace(
        t_s=t_s,
        status=np.where(judged, status, "warming_up"),
        common_loss=split.common,
        port_one_sided=split.port,
        stbd_one_sided=split.stbd,
        port_excited=excited[:, 0] & judged,
        stbd_excited=excited[:, 1] & judged,
    )
