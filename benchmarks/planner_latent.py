"""Benchmark: kontext-tiny in latent mode (the transformer edits the latents of a small autoencoder,
FLUX's own layout) against the pixel-patch default, on the materialised data of a run.

Trains the autoencoder (crops of training frames, all tasks), reports its reconstruction of the
held-out keyframes, trains a base editor on frame pairs (optionally a LoRA on the keyframe
transitions) and scores single-step edits of every held-out transition against identity.

    python -m benchmarks.planner_latent --out /tmp/latent --autoencoder-steps 600 --base-steps 400 \\
        --latent-channels 8 --downsample 4

Pictures (reconstructions, edits) go to --out; the numbers are printed as JSON. The editor is built,
trained, saved and loaded through the backend registry (kontext-tiny with its latent-mode options and
the autoencoder trained here as ``autoencoder_weights``).
"""

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from safetensors.torch import save_file

from sweet_pipeline.backends import BackendSettings, load_planner, make_backend
from sweet_pipeline.data.lerobot_io import read_episodes, read_sweet_meta
from sweet_pipeline.evaluation.metrics import keyframe_metrics
from sweet_pipeline.keyframes.annotation_io import load_annotations
from sweet_pipeline.keyframes.triplets import load_triplets
from sweet_pipeline.paths import artifact_dir
from sweet_pipeline.planner.base import ArrowCue
from sweet_pipeline.planner.data import FramePairSampler, MixedSampler, TransitionSampler
from sweet_pipeline.planner.kontext_tiny.autoencoder_kontext_tiny import TinyAutoencoder, TinyAutoencoderConfig
from sweet_pipeline.planner.training import TrainConfig, from_model_space, to_model_space, train_editor
from sweet_pipeline.tasks import TASK_NAMES


def _save_strip(path: Path, rows: list[np.ndarray]) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--home", default=None, help="SWEET_HOME of the materialised run (default $SWEET_HOME)")
    p.add_argument("--out", required=True, help="directory for checkpoints and pictures")
    p.add_argument("--autoencoder-steps", type=int, default=600, help="autoencoder steps, B=16 (default 600)")
    p.add_argument("--base-steps", type=int, default=400, help="base editor steps on frame pairs (default 400)")
    p.add_argument("--lora-steps", type=int, default=0, help="LoRA steps on keyframe transitions (default 0)")
    p.add_argument("--latent-channels", type=int, default=8, help="autoencoder latent channels (default 8)")
    p.add_argument("--downsample", type=int, default=4, choices=[4, 8], help="autoencoder downsampling (default 4)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    samplers, transitions = [], {}
    for task in TASK_NAMES:
        root = artifact_dir("raw_episodes", task, args.home) / "dataset"
        _, annotations = load_annotations(artifact_dir("keyframe_annotations", task, args.home) / "annotations.json")
        samplers.append(FramePairSampler(read_episodes(root, task), annotations,
                                         np.asarray(read_sweet_meta(root)["camera_matrix"]), arrow_dropout=0.5))
        transitions[task] = load_triplets(artifact_dir("arrow_frames", task, args.home))
    pairs = MixedSampler(samplers)
    report: dict = {"args": vars(args)}

    torch.manual_seed(0)
    ae = TinyAutoencoder(TinyAutoencoderConfig(latent_channels=args.latent_channels, downsample=args.downsample))
    s = train_editor(ae, pairs.sample, None, TrainConfig(steps=args.autoencoder_steps, batch_size=16, lr=1e-3,
                                                         warmup=50, checkpoint_every=100), out / "autoencoder")
    frames = np.concatenate([pairs.sample(np.random.default_rng([123, i]), 16).target for i in range(4)])
    ae.fit_normalisation(to_model_space(frames))
    held = np.concatenate([a["target_frames"][[k for k, i in enumerate(infos) if i.split == "heldout"]]
                           for a, infos in transitions.values()])
    with torch.no_grad():
        recon = from_model_space(ae.decode(ae.encode(to_model_space(held))))
    report["autoencoder"] = {"seconds": s["total_seconds"], **{k: v for k, v in keyframe_metrics(recon, held).items()
                                                               if isinstance(v, float)}}
    _save_strip(out / "autoencoder.png", [np.concatenate(list(held[::12][:6]), 1),
                                          np.concatenate(list(recon[::12][:6]), 1)])

    image_size = held.shape[1]  # the run's frame side
    side = image_size // args.downsample
    save_file(ae.state_dict(), str(out / "autoencoder.safetensors"))
    backend = make_backend("planner", "kontext-tiny", BackendSettings(
        image_size=image_size, inference_steps=8,
        options={"patch_size": max(1, side // 8), "latent_channels": args.latent_channels,
                 "autoencoder": ae.config.to_dict(), "autoencoder_weights": str(out / "autoencoder.safetensors")}))
    t0 = time.perf_counter()
    backend.train_base(pairs.sample, TrainConfig(steps=args.base_steps, batch_size=16, lr=1e-3, warmup=100,
                                                 checkpoint_every=100), out / "base")
    base_dir, lora_dir = out / "base_model", None
    base_dir.mkdir(exist_ok=True)
    backend.save_base(base_dir)
    if args.lora_steps:
        lora_data = MixedSampler([TransitionSampler(*transitions[t], arrow_dropout=0.5) for t in TASK_NAMES])
        lora_config = TrainConfig(steps=args.lora_steps, batch_size=16, lr=1e-3, warmup=20, seed=1, checkpoint_every=50)
        backend.train_lora(base_dir, lora_data.sample, lora_config, out / "lora")
        lora_dir = out / "lora_model"
        lora_dir.mkdir(exist_ok=True)
        backend.save_lora(lora_dir)
    report["editor_seconds"] = time.perf_counter() - t0
    planners = {steps: load_planner(base_dir, lora_dir, num_steps=steps) for steps in (2, 8)}
    for task, (arrays, infos) in transitions.items():
        ks = [k for k, i in enumerate(infos) if i.split == "heldout"]
        cues = [ArrowCue.of_transition(infos[k]) for k in ks]
        src, tgt = arrays["source_frames"][ks], arrays["target_frames"][ks]
        row = {"identity_ssim": keyframe_metrics(src, tgt)["ssim"]}
        for steps, planner in planners.items():
            edits = planner.edit_batch(src, [infos[k].prompt for k in ks], cues, seed=0)
            m = keyframe_metrics(edits, tgt)
            row[f"ssim_{steps}_steps"], row[f"psnr_{steps}_steps"] = m["ssim"], m["psnr"]
        _save_strip(out / f"edits_{task}.png", [np.concatenate([src[j], tgt[j], edits[j]], 1)
                                                for j in range(0, len(ks), max(1, len(ks) // 5))])
        report[task] = row
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
