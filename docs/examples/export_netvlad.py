"""Export a NetVLAD-like global descriptor network for ``--global torchscript:PATH``.

    python docs/examples/export_netvlad.py --out netvlad.pt [--weights STATE_DICT.pth]

colmap_cd calls the exported module on (B, 3, h, w) float32 RGB in [0, 1] (the longer side
resized to ``input_size``) and expects (B, D) descriptors; it L2-normalises them and compares
them by dot product (``describe``, ``propagate``'s similarity rho, the localiser's retrieval).

The network is a small convolutional backbone and a NetVLAD layer (Arandjelovic et al., CVPR
2016): soft assignment of local features to K clusters by a 1x1 convolution, residuals to the
cluster centres summed per cluster, intra-normalised, flattened and L2-normalised. Load your
trained weights (a NetVLAD on VGG16, or any network with the same contract) and export it the
same way. Without --weights the network is untrained, which is only good for checking the
plumbing.
"""

import argparse

import torch
import torch.nn.functional as F
from torch import nn


class NetVLAD(nn.Module):
    def __init__(self, num_clusters: int = 16, dim: int = 64):
        super().__init__()
        self.assign = nn.Conv2d(dim, num_clusters, 1, bias=True)
        self.centres = nn.Parameter(torch.randn(num_clusters, dim) * 0.1)

    def forward(self, features):  # (B, C, h, w) -> (B, K * C)
        features = F.normalize(features, dim=1)
        soft = F.softmax(self.assign(features), dim=1).flatten(2)  # (B, K, N)
        flat = features.flatten(2)  # (B, C, N)
        vlad = torch.einsum("bkn,bcn->bkc", soft, flat) - soft.sum(2).unsqueeze(2) * self.centres.unsqueeze(0)
        vlad = F.normalize(vlad, dim=2)  # intra-normalisation
        return F.normalize(vlad.flatten(1), dim=1)


class ColmapCdGlobal(nn.Module):
    """The contract colmap_cd expects: RGB in [0, 1] -> (B, D) global descriptors."""

    def __init__(self, num_clusters: int = 16):
        super().__init__()
        layers, channels = [], 3
        for width in (32, 64, 64):
            layers += [nn.Conv2d(channels, width, 3, stride=2, padding=1), nn.ReLU()]
            channels = width
        self.backbone = nn.Sequential(*layers)
        self.pool = NetVLAD(num_clusters, channels)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, x):
        return self.pool(self.backbone((x - self.mean) / self.std))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="TorchScript file to write")
    parser.add_argument("--weights", help="a state_dict for the network (torch.save(model.state_dict()))")
    parser.add_argument("--clusters", type=int, default=16)
    args = parser.parse_args()
    torch.manual_seed(0)
    network = ColmapCdGlobal(args.clusters)
    if args.weights:
        network.load_state_dict(torch.load(args.weights, map_location="cpu", weights_only=True))
    else:
        print("no --weights: exporting an untrained network (for checking the plumbing only)")
    scripted = torch.jit.script(network.eval())
    with torch.no_grad():  # the contract, checked before the file is written
        descriptors = scripted(torch.rand(2, 3, 96, 128))
    assert descriptors.shape == (2, args.clusters * 64), descriptors.shape
    scripted.save(args.out)
    print(f"wrote {args.out}: use --global torchscript:{args.out}")


if __name__ == "__main__":
    main()
