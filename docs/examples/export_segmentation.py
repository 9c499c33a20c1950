"""Export a semantic segmentation network for ``--semantics torchscript:PATH``.

    python docs/examples/export_segmentation.py --out segmentation.pt [--weights STATE_DICT.pth]

colmap_cd calls the exported module on (B, 3, h, w) float32 RGB in [0, 1] (the longer side
resized to the backend's input size) and expects (B, 150, h', w') ADE20K-150 logits, in the
SceneParsing benchmark's class order (colmap_cd/segmentation/ade20k.py); it resizes the logits
back to the image (bilinear) and takes the argmax. Whatever the network needs besides
(ImageNet normalisation, padding to a multiple of its stride) belongs inside the exported
module, as below, so the file is all colmap_cd needs.

The network here is a small fully convolutional encoder-decoder standing in for yours (a
SegFormer, DeepLab or PSPNet trained on ADE20K): load your weights into your own nn.Module and
wrap it the same way. Without --weights the network is untrained, which is only good for
checking the plumbing.
"""

import argparse

import torch
import torch.nn.functional as F
from torch import nn

NUM_CLASSES = 150  # ADE20K-150


class TinySegmenter(nn.Module):
    """Stride-8 encoder, 1x1 classifier, bilinear upsampling."""

    def __init__(self, num_classes: int = NUM_CLASSES):
        super().__init__()
        layers, channels = [], 3
        for width in (32, 64, 128):
            layers += [nn.Conv2d(channels, width, 3, stride=2, padding=1), nn.BatchNorm2d(width), nn.ReLU()]
            channels = width
        self.encoder = nn.Sequential(*layers)
        self.classifier = nn.Conv2d(channels, num_classes, 1)

    def forward(self, x):
        logits = self.classifier(self.encoder(x))
        return F.interpolate(logits, size=x.shape[2:], mode="bilinear", align_corners=False)


class ColmapCdSegmentation(nn.Module):
    """The contract colmap_cd expects: RGB in [0, 1] -> ADE20K-150 logits."""

    def __init__(self, network: nn.Module, stride: int = 8):
        super().__init__()
        self.network = network
        self.stride = stride
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, x):
        h, w = x.shape[2], x.shape[3]
        pad_h, pad_w = (-h) % self.stride, (-w) % self.stride
        x = F.pad((x - self.mean) / self.std, [0, pad_w, 0, pad_h], mode="replicate")
        return self.network(x)[:, :, :h, :w]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="TorchScript file to write")
    parser.add_argument("--weights", help="a state_dict for the network (torch.save(model.state_dict()))")
    args = parser.parse_args()
    network = TinySegmenter()
    if args.weights:
        network.load_state_dict(torch.load(args.weights, map_location="cpu", weights_only=True))
    else:
        print("no --weights: exporting an untrained network (for checking the plumbing only)")
    module = ColmapCdSegmentation(network.eval()).eval()
    scripted = torch.jit.script(module)
    with torch.no_grad():  # the contract, checked before the file is written
        logits = scripted(torch.rand(2, 3, 90, 120))
    assert logits.shape == (2, NUM_CLASSES, 90, 120), logits.shape
    scripted.save(args.out)
    print(f"wrote {args.out}: use --semantics torchscript:{args.out}")


if __name__ == "__main__":
    main()
