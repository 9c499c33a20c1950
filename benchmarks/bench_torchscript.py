"""TorchScript semantic backend: images per second, one image per forward pass against batches.

    python benchmarks/bench_torchscript.py [--images N] [--threads T] [--results FILE.json]

Scripts a small fully convolutional network (4 strided 3x3 convolutions, 150 ADE20K logits at
1/16 resolution; random weights — the speed, not the labels, is measured), saves it, loads it
through colmap_cd's ``torchscript:PATH`` backend, and labels N 640x480 images with
``predict`` (one forward pass each, the baseline) and ``predict_batch`` at several batch sizes.
"""

import sys
import tempfile
import time
from pathlib import Path

import harness
import numpy as np
import torch

from colmap_cd.kernel.segmentation.semantic import semantic_backend


class SmallFCN(torch.nn.Module):
    def __init__(self):
        super().__init__()
        widths = [3, 32, 64, 96, 128]
        layers = []
        for cin, cout in zip(widths[:-1], widths[1:]):
            layers += [torch.nn.Conv2d(cin, cout, 3, stride=2, padding=1), torch.nn.ReLU()]
        self.body = torch.nn.Sequential(*layers)
        self.head = torch.nn.Conv2d(widths[-1], 150, 1)

    def forward(self, x):
        return self.head(self.body(x))


def run(num_images: int, threads: int, results: harness.Results) -> int:
    torch.manual_seed(0)
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(num_images)]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fcn.pt"
        torch.jit.script(SmallFCN().eval()).save(str(path))
        backend = semantic_backend(f"torchscript:{path}")
        backend.predict("warm-up", images[0])
        t0 = time.perf_counter()
        reference = [backend.predict("x", image) for image in images]
        single = time.perf_counter() - t0
        print(f"{num_images} images 640x480, input 512 px, {threads} threads")
        table = results.table("modes", [("mode", "mode", "{}"), ("images_per_s", "images/s", "{:.1f}"),
                                        ("speed_up", "vs one per pass", "{:.2f}x"), ("same", "same labels", "{}")])
        table.add(mode="one image per forward pass (predict)", images_per_s=num_images / single, speed_up=1.0,
                  same="yes")
        differ = False
        for batch in (2, 4, 8):
            t0 = time.perf_counter()
            labels = []
            for s in range(0, num_images, batch):
                labels += backend.predict_batch(images[s:s + batch])
            elapsed = time.perf_counter() - t0
            same = all((a == b).mean() > 0.999 for a, b in zip(labels, reference))
            differ |= not same
            table.add(mode=f"batches of {batch} (predict_batch)", images_per_s=num_images / elapsed,
                      speed_up=single / elapsed, same="yes" if same else "NO")
    results.write()
    return 1 if differ else 0


if __name__ == "__main__":
    parser = harness.parser(__doc__)
    parser.add_argument("--images", type=int, default=32, metavar="N", help="images labelled (default: 32)")
    parser.add_argument("--threads", type=int, default=2, metavar="T", help="torch threads (default: 2)")
    args = harness.parse(parser)
    sys.exit(run(args.images, args.threads, harness.Results(__file__, args)))
