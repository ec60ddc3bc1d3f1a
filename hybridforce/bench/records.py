"""The record format of every benchmark and its plain-text rendering.

A benchmark returns a list of records ``{"name", "size", "metric", "value", "unit", ...}``:
``size`` is the edge of the cubic working grid (32, 64), or None for a benchmark without a
grid (the estimators work on descriptor matrices); extra keys such as ``device`` or
``n_train`` are allowed.
"""

from __future__ import annotations

__all__ = ["record", "format_benchmark"]


def record(name: str, size: int | None, metric: str, value: float, unit: str, **extra) -> dict:
    """One benchmark figure in the common record format."""
    return {"name": name, "size": None if size is None else int(size), "metric": metric,
            "value": None if value is None else float(value), "unit": unit, **extra}


def format_benchmark(result: dict) -> str:
    """A plain-text table of a benchmark result."""
    lines = [f"benchmark {result['benchmark']}"]
    for r in result["records"]:
        size = "-" if r["size"] is None else r["size"]
        value = "-" if r["value"] is None else f"{r['value']:.4g}"
        lines.append(f"  {r['name']:<24} {size:>4}  {r['metric']:<24} {value:>12} {r['unit']}")
    return "\n".join(lines)
