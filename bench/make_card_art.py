"""Generate the Concentration card art in web_assets/cards/ (run once; the SVGs are committed).

Twelve faces, each a distinct shape in a distinct colour, so pairs differ in both shape and hue
(readable for colour-blind participants), plus a card back.
"""

from __future__ import annotations

import math
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "web_assets" / "cards"

W, H = 100, 140
CX, CY = 50, 70


def star(n: int, r1: float, r2: float, rot: float = -90) -> str:
    pts = []
    for i in range(2 * n):
        r = r1 if i % 2 == 0 else r2
        a = math.radians(rot + i * 180 / n)
        pts.append(f"{CX + r * math.cos(a):.1f},{CY + r * math.sin(a):.1f}")
    return " ".join(pts)


def poly(n: int, r: float, rot: float = -90) -> str:
    return " ".join(
        f"{CX + r * math.cos(math.radians(rot + i * 360 / n)):.1f},"
        f"{CY + r * math.sin(math.radians(rot + i * 360 / n)):.1f}"
        for i in range(n)
    )


FACES = {
    "sun": (
        "#f59e0b",
        f'<circle cx="{CX}" cy="{CY}" r="18"/><polygon points="{star(12, 34, 20)}" opacity="0.55"/>',
    ),
    "star": ("#eab308", f'<polygon points="{star(5, 34, 14)}"/>'),
    "heart": (
        "#e11d48",
        '<path d="M50 100 C15 75 18 45 36 42 C45 41 50 48 50 54 C50 48 55 41 64 42 C82 45 85 75 50 100Z"/>',
    ),
    "drop": ("#0284c7", '<path d="M50 34 C62 54 74 66 74 80 A24 24 0 0 1 26 80 C26 66 38 54 50 34Z"/>'),
    "leaf": (
        "#16a34a",
        '<path d="M28 98 C26 62 48 40 78 38 C80 70 60 96 28 98Z"/><path d="M30 96 L70 48" stroke="#fff" stroke-width="3" fill="none"/>',
    ),
    "moon": ("#6366f1", '<path d="M62 38 A34 34 0 1 0 62 102 A26 26 0 1 1 62 38Z"/>'),
    "bolt": ("#f97316", '<polygon points="56,32 30,76 48,76 42,108 70,62 52,62"/>'),
    "hexagon": ("#0d9488", f'<polygon points="{poly(6, 32, 0)}"/>'),
    "diamond": ("#db2777", '<polygon points="50,32 76,70 50,108 24,70"/>'),
    "cross": ("#dc2626", '<path d="M40 38 H60 V60 H82 V80 H60 V102 H40 V80 H18 V60 H40Z"/>'),
    "ring": (
        "#7c3aed",
        f'<circle cx="{CX}" cy="{CY}" r="30" fill="none" stroke-width="12" stroke="#7c3aed"/><circle cx="{CX}" cy="{CY}" r="8"/>',
    ),
    "triangle": ("#65a30d", '<polygon points="50,34 82,98 18,98"/>'),
}


def card(color: str, body: str) -> str:
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {W} {H}" width="{W}" height="{H}">'
        f'<rect x="2" y="2" width="{W - 4}" height="{H - 4}" rx="10" fill="#ffffff" stroke="#cbd5e1" stroke-width="3"/>'
        f'<g fill="{color}">{body}</g></svg>\n'
    )


BACK = (
    f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {W} {H}" width="{W}" height="{H}">'
    '<defs><pattern id="p" width="14" height="14" patternUnits="userSpaceOnUse" patternTransform="rotate(45)">'
    '<rect width="14" height="14" fill="#1e3a8a"/><rect width="7" height="14" fill="#1d4ed8"/></pattern></defs>'
    f'<rect x="2" y="2" width="{W - 4}" height="{H - 4}" rx="10" fill="url(#p)" stroke="#0f172a" stroke-width="3"/>'
    f'<circle cx="{CX}" cy="{CY}" r="18" fill="#f8fafc" opacity="0.9"/>'
    f'<text x="{CX}" y="{CY + 8}" font-family="sans-serif" font-size="22" font-weight="bold" text-anchor="middle" fill="#1e3a8a">?</text>'
    "</svg>\n"
)


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, (color, body) in FACES.items():
        (OUT / f"{name}.svg").write_text(card(color, body))
    (OUT / "back.svg").write_text(BACK)
    print(f"wrote {len(FACES)} faces and a back to {OUT}")


if __name__ == "__main__":
    main()
