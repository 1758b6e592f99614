"""The text tables ``datagen`` prints."""

from __future__ import annotations

from oetr.geometry.boxes import SCALE_STRATUM_NAMES


def print_build_summary(manifest: dict) -> None:
    """One row per scene of a build's manifest (counts, strata, skips, seconds), then its exclusions and skips."""
    rows = []
    for scene, st in manifest["scenes"].items():
        skipped = {**{f"view:{k}": v for k, v in st["views_skipped"].items()}, **st["pairs_skipped"]}
        rows.append(
            {
                "scene": scene,
                "split": st["split"],
                "gt": st["gt"],
                "views": st["views"],
                "candidates": st["candidates"],
                "scored": st["scored"],
                "in_range": st["in_range"],
                "pairs": st["pairs"],
                **{k: st["strata"].get(k, 0) for k in SCALE_STRATUM_NAMES},
                "skipped": ", ".join(f"{k}={v}" for k, v in skipped.items()) or "-",
                "seconds": round(sum(st["seconds"].values()), 1),
            }
        )
    print_rows(rows)
    if manifest["excluded_scenes"]:
        print(f"excluded from every split ({manifest['config']['exclude']}): {', '.join(manifest['excluded_scenes'])}")
    if manifest["skipped_scenes"]:
        print(f"skipped scenes: {', '.join(f'{k} ({v})' for k, v in manifest['skipped_scenes'].items())}")
    if manifest.get("rebuilt_scenes"):
        rebuilt = "; ".join(
            f"{scene} ({', '.join(f'{shard}: {why}' for shard, why in shards.items())})"
            for scene, shards in manifest["rebuilt_scenes"].items()
        )
        print(f"rebuilt (a shard was missing or damaged): {rebuilt}")
    strata = "  ".join(f"{k}: {v}" for k, v in manifest["strata"].items())
    print(f"pairs per scale-ratio stratum: {strata}")


def print_rows(rows: list[dict]) -> None:
    """Dicts with the same keys as an aligned text table."""
    if not rows:
        print("(nothing)")
        return
    headers = list(rows[0])
    cells = [[str(r[h]) for h in headers] for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)))
    for c in cells:
        print("  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)))


def print_scene_table(rows: list[dict]) -> None:
    """``datagen inspect``'s table of scene summaries (:meth:`datagen.scene.Scene.summary`)."""
    headers = ["scene", "views", "with_depth", "points3D", "covisible_pairs", "skipped"]
    cells = [
        [str(r[h]) if h != "skipped" else (", ".join(f"{k}={v}" for k, v in r[h].items()) or "-") for h in headers]
        for r in rows
    ]
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)))
    for c in cells:
        print("  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)))
    total_views = sum(r["views"] for r in rows)
    print(f"{len(rows)} scene(s), {total_views} views")
