"""Matplotlib figures of the offline reports as base64 PNG text for HTML pages."""

from __future__ import annotations

import base64
import io


def png(fig) -> str:
    """``fig`` as base64-encoded PNG (90 dpi, tight box); the figure is closed."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()
