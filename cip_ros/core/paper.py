"""Published figures of the paper, for side-by-side reports (never used by a controller)."""

from __future__ import annotations

# Table II: stabilisation, T = running time of the experiment.
TABLE_II: dict[str, dict[str, float]] = {
    'ilqr': {'iae_x': 1.6714, 'iae_theta': 0.1209, 'iac': 7.8814},
    'smc': {'iae_x': 0.6233, 'iae_theta': 0.1292, 'iac': 16.0692},
}

# Table III: the present controller for several alpha (0.7 is Table II's row).
TABLE_III: dict[float, dict[str, float]] = {
    0.3: {'iae_x': 0.5855, 'iae_theta': 0.3160, 'iac': 74.5306},
    0.5: {'iae_x': 0.5763, 'iae_theta': 0.1793, 'iac': 32.07},
    0.7: TABLE_II['smc'],
    0.9: {'iae_x': 0.6982, 'iae_theta': 0.1060, 'iac': 9.48},
}

# Text of Section IV: peak cart excursion in stabilisation (m).
PEAK_CART_M: dict[str, float] = {'ilqr': 0.26, 'smc': 0.18}


def paper_row(controller_type: str, alpha: float | None, scenario: str | None
              ) -> dict[str, float] | None:
    """The paper's figures a run is comparable with; None for runs the paper did not make.

    Tables II and III are the stabilisation experiment: ILQR is Table II's row; SMC is
    Table III's row of its alpha (0.7, Table II's SMC, when alpha is None); the peak cart
    excursion of the text comes with the ILQR and the alpha 0.7 SMC rows.
    """
    if scenario != 'stabilization':
        return None
    if controller_type == 'ilqr':
        return {**TABLE_II['ilqr'], 'peak_cart_m': PEAK_CART_M['ilqr']}
    if controller_type != 'smc':
        return None
    key = 0.7 if alpha is None else round(alpha, 3)
    row = TABLE_III.get(key)
    if row is None:
        return None
    return {**row, **({'peak_cart_m': PEAK_CART_M['smc']} if key == 0.7 else {})}
