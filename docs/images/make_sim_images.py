"""Regenerate the simulated-world pictures in docs/images/ (matplotlib, Agg backend).

Run: .venv/bin/python docs/images/make_sim_images.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402

from oralscan.sim_twin.jaws import ReferenceSurfaces, generate_jaw  # noqa: E402
from oralscan.sim_twin.scanner import SimScanner  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from bench_sim import look_at  # noqa: E402

OUT = Path(__file__).resolve().parent


def shaded(jaw, T, f=700.0, size=(900, 640)):
    """An RGB render of the jaw from T_world_camera, each tooth in its own colour."""
    W, H = size
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(jaw.vertices.astype(np.float32)),
                        o3d.core.Tensor(jaw.faces.astype(np.uint32)))
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones((H, W))], -1).reshape(-1, 3) @ T[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    ok = np.isfinite(hit["t_hit"].numpy())
    n = hit["primitive_normals"].numpy()
    light = np.array([0.2, -0.4, 1.0])
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.clip(n @ light, 0.0, 1.0)
    lab = np.zeros(len(ok), dtype=int)
    pid = hit["primitive_ids"].numpy()
    lab[ok] = jaw.labels[jaw.faces[pid[ok], 0]]
    ids = list(jaw.tooth_ids)
    cmap = plt.get_cmap("tab20")
    col = np.array([[0.86, 0.52, 0.52]] * len(ok))
    for k, t in enumerate(ids):
        col[lab == t] = cmap(k % 20)[:3]
    img = col * shade[:, None]
    img[~ok] = 1.0
    return img.reshape(H, W, 3), ids, cmap


def main() -> None:
    jaw = generate_jaw(3, "lower")
    views = [look_at(np.array([0.0, -0.012, 0.085]), np.array([0.0, 0.004, 0.0]), up=(0, 1, 0)),
             look_at(np.array([0.055, 0.055, 0.035]), np.array([0.0, 0.0, 0.0]))]
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    for ax, T in zip(axes, views):
        img, ids, cmap = shaded(jaw, T)
        ax.imshow(img)
        ax.axis("off")
    handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(k % 20)) for k in range(len(ids))]
    fig.legend(handles, [str(t) for t in ids], ncol=len(ids), loc="lower center", fontsize=8,
               title="FDI tooth (gingiva = pink)", frameon=False)
    fig.suptitle(f"Procedural jaw {jaw.id}: {len(jaw.vertices)} vertices, labels by tooth")
    fig.savefig(OUT / "jaw_by_tooth.png", dpi=90, bbox_inches="tight")
    plt.close(fig)

    # one simulated depth frame: buccal-occlusal view of the first molar at 11.5 mm
    scanner = SimScanner()
    scanner.set_mesh(jaw.vertices, jaw.faces)
    Tt = jaw.tooth_frames[46]
    target = Tt[:3, 3] + Tt[:3, 2] * 0.005
    view = (Tt[:3, 1] + 1.5 * Tt[:3, 2])
    view /= np.linalg.norm(view)
    T = look_at(target + view * 0.0115, target, up=Tt[:3, 0])
    depth = scanner.render(T, np.random.default_rng(0))
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6))
    im = axes[0].imshow(depth * 1e3, cmap="viridis")
    axes[0].set_title("simulated depth frame, 120 x 144, z-depth (mm); white = NaN")
    axes[0].set_xlabel("column u")
    axes[0].set_ylabel("row v")
    fig.colorbar(im, ax=axes[0], fraction=0.04)
    img, _, _ = shaded(jaw, look_at(target + view * 0.05, target, up=Tt[:3, 0]), f=900)
    axes[1].imshow(img)
    axes[1].set_title("the same view from 50 mm (tooth 46 at the centre)")
    axes[1].axis("off")
    fig.savefig(OUT / "depth_frame.png", dpi=90, bbox_inches="tight")
    plt.close(fig)

    ref = ReferenceSurfaces.from_jaw(jaw)
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    sel = np.isin(ref.tooth, [45, 46, 47])
    colours = np.where(ref.is_gum[sel, None], [[0.85, 0.5, 0.5, 1.0]],
                       plt.get_cmap("tab10")(np.clip(ref.region[sel], 0, 9)))
    p = ref.points[sel] * 1e3
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=colours, s=2)
    ax.set_title("reference samples of 45-47: local regions (colours), adjacent gum (pink)")
    ax.set_box_aspect(np.ptp(p, axis=0))
    fig.savefig(OUT / "reference_regions.png", dpi=90, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    main()
