#!/usr/bin/env python3
"""PyTorch CPU peer of cobev's training step (issue 13): the network of a cobev detector config
(JSON, e.g. configs/cpu_r18.json), built in plain PyTorch with the same parameter names, the same
batch and input size, the same losses (gaussian focal heatmap + L1 box per head task, BEVDepth's
bin BCE on the depth and height distributions when the config weights them) and the same
optimizer (AdamW, gradient clipping), on random weights and random inputs. Prints the forward,
backward and optimizer time of every step and writes them as JSON.

    python3 -m venv /tmp/torchvenv && /tmp/torchvenv/bin/pip install -r scripts/bench/requirements.txt
    /tmp/torchvenv/bin/python scripts/bench/torch_train_step.py --config configs/cpu_r18.json \
        --batch 4 --steps 8 --threads 2 --shapes /tmp/shapes.json --out /tmp/torch_step.json

`--shapes` takes `cobev model-info --config C --shapes FILE`: every tensor name and shape of the
project's network, compared name by name with this peer's state_dict (the run stops on a
difference). Written from the project's docs/architecture.md and notes/architecture.md, not from
its Rust code; the modules mirror the reference (BEVHeight / CoBEV, mmdet, torchvision).

What differs from a real training step, on purpose: the inputs and targets are random (one
fixed roadside camera, its voxel indices computed once, as a dataset of one camera would allow);
no data loading; the depth and height targets cover every feature cell (the dense supervision of
the synthetic set covers nearly all).
"""
import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from torchvision.ops import deform_conv2d


# ----------------------------------------------------------------------------------------------
# config
# ----------------------------------------------------------------------------------------------
def load_config(path):
    """A cobev detector config, or a training config (its `model` file, batch, lr, clipping)."""
    c = json.load(open(path))
    train = {}
    if 'model' in c:
        train = c.get('train', {})
        m = c['model']
        c = json.load(open(os.path.join(os.path.dirname(os.path.abspath(path)), m))) if isinstance(m, str) else m
    fr = c['frustum']
    d = fr['depth']
    nd = int(math.floor((d['max'] - d['min']) / d['step'] + 1e-9))
    h = fr['height']
    lifting = c.get('lifting', {})
    bev = c.get('bev_encoder', {})
    head = c.get('head', {})
    loss = c.get('loss', {})
    grid = c['grid']
    dims = [int(round((b[1] - b[0]) / b[2])) for b in (grid['x_bound'], grid['y_bound'], grid['z_bound'])]
    return dict(
        raw=c, final_dim=fr['final_dim'], down=fr['downsample'],
        batch=train.get('batch_size'), lr=train.get('lr'),
        weight_decay=train.get('optimizer', {}).get('weight_decay'), grad_clip=train.get('grad_clip_norm'),
        depth_bins=[d['min'] + i * d['step'] for i in range(nd)],
        height_bins=[h['min'] + (j / h['count']) ** h.get('alpha', 1.5) * (h['max'] - h['min'])
                     for j in range(h['count'])],
        grid=grid, grid_dims=dims,
        backbone_depth=c.get('backbone', {}).get('depth', 50),
        backbone_width=c.get('backbone', {}).get('width', 64),
        # as cobev: frozen stages only apply to pretrained weights
        frozen_stages=c.get('backbone', {}).get('frozen_stages', 0) if c.get('backbone', {}).get('pretrained') else -1,
        neck_strides=c['image_neck']['upsample_strides'], neck_out=c['image_neck']['out_channels'],
        mode=lifting.get('mode', 'hybrid'), ctx=lifting.get('context_channels', 80),
        mid=lifting.get('mid_channels', 512), dropout=lifting.get('aspp_dropout', 0.5),
        camera_norm=lifting.get('camera_norm', 'batch'),
        fusion=c.get('fusion', {}).get('method', 'cfs'),
        cfs_variant=c.get('fusion', {}).get('cfs_variant', 'paper'),
        cfs_r=c.get('fusion', {}).get('cfs_reduction_ratio', 16),
        bev_base=bev.get('base_channels', 160), bev_strides=bev.get('strides', [1, 2, 2]),
        bev_neck_out=bev.get('neck_out_channels', [64, 64, 64, 64]),
        tasks=head['tasks'], share=head.get('share_conv_channels', 64),
        head_conv=head.get('head_conv', 64), final_kernel=head.get('final_kernel', 3),
        velocity=head.get('velocity', True),
        focal_alpha=loss.get('focal_alpha', 2.0), focal_gamma=loss.get('focal_gamma', 4.0),
        bbox_weight=loss.get('bbox_weight', 0.25), heatmap_weight=loss.get('heatmap_weight', 1.0),
        depth_weight=loss.get('depth_weight'), height_weight=loss.get('height_weight'),
    )


# ----------------------------------------------------------------------------------------------
# modules (names as the reference's state_dict)
# ----------------------------------------------------------------------------------------------
class BasicBlock(nn.Module):
    """torchvision / mmdet BasicBlock: conv1, bn1, conv2, bn2, downsample.{0,1}."""

    def __init__(self, cin, cout, stride=1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ImageBackbone(nn.Module):
    """torchvision ResNet without avgpool / fc; returns the four stages."""

    def __init__(self, depth, width=64):
        super().__init__()
        m = getattr(torchvision.models, f'resnet{depth}')(weights=None)
        if width != 64:
            # cobev's `backbone.width`: the stem and every stage scaled by width / 64 (torchvision
            # hard-codes 64, so the stages are rebuilt with its own _make_layer).
            block = type(m.layer1[0])
            blocks = [len(m.layer1), len(m.layer2), len(m.layer3), len(m.layer4)]
            m.inplanes = width
            m.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
            m.bn1 = nn.BatchNorm2d(width)
            m.layer1 = m._make_layer(block, width, blocks[0])
            m.layer2 = m._make_layer(block, 2 * width, blocks[1], stride=2)
            m.layer3 = m._make_layer(block, 4 * width, blocks[2], stride=2)
            m.layer4 = m._make_layer(block, 8 * width, blocks[3], stride=2)
        self.conv1, self.bn1, self.maxpool = m.conv1, m.bn1, m.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = m.layer1, m.layer2, m.layer3, m.layer4

    def forward(self, x):
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        return [c2, c3, c4, self.layer4(c4)]


class SECONDFPN(nn.Module):
    """mmdet3d SECONDFPN: stride < 1 a strided conv, stride >= 1 a transposed conv (kernel =
    stride), BN(eps 1e-3, momentum 0.01), ReLU, concatenated."""

    def __init__(self, cins, strides, couts):
        super().__init__()
        blocks = []
        for cin, s, cout in zip(cins, strides, couts):
            if s < 1:
                k = int(round(1 / s))
                conv = nn.Conv2d(cin, cout, k, k, bias=False)
            else:
                conv = nn.ConvTranspose2d(cin, cout, int(s), int(s), bias=False)
            blocks.append(nn.Sequential(conv, nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True)))
        self.deblocks = nn.ModuleList(blocks)

    def forward(self, xs):
        return torch.cat([blk(x) for blk, x in zip(self.deblocks, xs)], 1)


class Mlp(nn.Module):
    def __init__(self, cin, hid, cout):
        super().__init__()
        self.fc1 = nn.Linear(cin, hid)
        self.fc2 = nn.Linear(hid, cout)

    def forward(self, x):
        return self.fc2(F.relu(self.fc1(x)))


class SELayer(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv_reduce = nn.Conv2d(c, c, 1)
        self.conv_expand = nn.Conv2d(c, c, 1)

    def forward(self, x, m):
        return x * torch.sigmoid(self.conv_expand(F.relu(self.conv_reduce(m))))


class ASPPModule(nn.Module):
    def __init__(self, cin, cout, k, d):
        super().__init__()
        self.atrous_conv = nn.Conv2d(cin, cout, k, 1, 0 if k == 1 else d, dilation=d, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x):
        return F.relu(self.bn(self.atrous_conv(x)))


class ASPP(nn.Module):
    """BEVDepth's ASPP: 1x1 + three 3x3 atrous (6, 12, 18) + image pooling, 1x1 projection."""

    def __init__(self, cin, mid, dropout):
        super().__init__()
        self.aspp1 = ASPPModule(cin, mid, 1, 1)
        self.aspp2 = ASPPModule(cin, mid, 3, 6)
        self.aspp3 = ASPPModule(cin, mid, 3, 12)
        self.aspp4 = ASPPModule(cin, mid, 3, 18)
        self.global_avg_pool = nn.Sequential(nn.AdaptiveAvgPool2d((1, 1)), nn.Conv2d(cin, mid, 1, bias=False),
                                             nn.BatchNorm2d(mid), nn.ReLU())
        self.conv1 = nn.Conv2d(5 * mid, mid, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        g = F.interpolate(self.global_avg_pool(x), size=x.shape[2:], mode='bilinear', align_corners=True)
        y = torch.cat([self.aspp1(x), self.aspp2(x), self.aspp3(x), self.aspp4(x), g], 1)
        return self.dropout(F.relu(self.bn1(self.conv1(y))))


class DCN(nn.Module):
    """mmcv DeformConv2dPack: 3x3, pad 1, groups 4, one offset group, no bias."""

    def __init__(self, c, groups=4):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(c, c // groups, 3, 3))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        self.conv_offset = nn.Conv2d(c, 18, 3, 1, 1)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x):
        return deform_conv2d(x, self.conv_offset(x), self.weight, padding=(1, 1))


class DepthHeightNet(nn.Module):
    def __init__(self, cin, cfg):
        super().__init__()
        mid, ctx, p = cfg['mid'], cfg['ctx'], cfg['dropout']
        self.mode = cfg['mode']
        self.reduce_conv = nn.Sequential(nn.Conv2d(cin, mid, 3, 1, 1), nn.BatchNorm2d(mid), nn.ReLU(inplace=True))
        self.bn = nn.BatchNorm1d(27)
        self.context_mlp = Mlp(27, mid, mid)
        self.context_se = SELayer(mid)
        self.context_conv = nn.Conv2d(mid, ctx, 1)

        def branch():
            return [BasicBlock(mid, mid), BasicBlock(mid, mid), BasicBlock(mid, mid), ASPP(mid, mid, p), DCN(mid)]
        if self.mode in ('hybrid', 'depth_only'):
            self.depth_mlp = Mlp(27, mid, mid)
            self.depth_se = SELayer(mid)
            self.depth_conv = nn.Sequential(*branch(), nn.Conv2d(mid, len(cfg['depth_bins']), 1))
        if self.mode in ('hybrid', 'height_only'):
            self.height_mlp = Mlp(27, mid, mid)
            self.height_se = SELayer(mid)
            self.height_conv = nn.Sequential(*branch())
            self.height_layer = nn.Conv2d(mid, len(cfg['height_bins']), 1)

    def forward(self, x, cam):
        x = self.reduce_conv(x)
        m = self.bn(cam)
        context = self.context_conv(self.context_se(x, self.context_mlp(m)[..., None, None]))
        depth = height = None
        if hasattr(self, 'depth_conv'):
            depth = self.depth_conv(self.depth_se(x, self.depth_mlp(m)[..., None, None]))
        if hasattr(self, 'height_conv'):
            height = self.height_layer(self.height_conv(self.height_se(x, self.height_mlp(m)[..., None, None])))
        return context, depth, height


def cbr3d(cin, cout, k, stride=1, bias=False, eps=1e-5, mom=0.1):
    return nn.Sequential(nn.Conv3d(cin, cout, k, stride, k // 2, bias=bias), nn.BatchNorm3d(cout, eps=eps, momentum=mom),
                         nn.ReLU(inplace=True))


class BasicBlock3d(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv1 = nn.Conv3d(c, c, 3, 1, 1, bias=False)
        self.bn1 = nn.BatchNorm3d(c)
        self.conv2 = nn.Conv3d(c, c, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm3d(c)

    def forward(self, x):
        return F.relu(self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x))))) + x)


class VolumeReduce(nn.Module):
    def __init__(self, c, cout):
        super().__init__()
        self.model = nn.Sequential(
            BasicBlock3d(c), cbr3d(c, 2 * c, 3, (1, 1, 2), bias=True),
            BasicBlock3d(2 * c), cbr3d(2 * c, 4 * c, 3, (1, 1, 2), bias=True),
            BasicBlock3d(4 * c), cbr3d(4 * c, cout, 3, (1, 1, 2), bias=True))

    def forward(self, x):
        x = self.model(x)
        return x[..., 0].transpose(-1, -2)          # [B, C, X, Y] -> [B, C, Y, X]


class ChannelGate3d(nn.Module):
    def __init__(self, c2, r, cout):
        super().__init__()
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(c2, c2 // r), nn.ReLU(), nn.Linear(c2 // r, cout))

    def forward(self, g):
        return torch.sigmoid(self.mlp(g.mean((2, 3, 4), keepdim=True)) + self.mlp(g.amax((2, 3, 4), keepdim=True)))


class SpatialConv(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv3d(2, 1, 7, 1, 3, bias=False)
        self.bn = nn.BatchNorm3d(1, eps=1e-5, momentum=0.01)

    def forward(self, x):
        return self.bn(self.conv(x))


class SpatialGate3d(nn.Module):
    def __init__(self):
        super().__init__()
        self.spatial = SpatialConv()

    def forward(self, f):
        return torch.sigmoid(self.spatial(torch.cat([f.amax(1, keepdim=True), f.mean(1, keepdim=True)], 1)))


class CBAM3d(nn.Module):
    def __init__(self, c, r):
        super().__init__()
        self.ChannelGate3d = ChannelGate3d(2 * c, r, c)
        self.SpatialGate3d = SpatialGate3d()


class CFSFusion(nn.Module):
    """Paper CFS (F1 + F2 into the volume reduction) or the reference's (F2 only)."""

    def __init__(self, c, r, variant):
        super().__init__()
        self.img_enc = cbr3d(c, c, 7, eps=1e-3, mom=0.01)
        self.pts_enc = cbr3d(c, c, 7, eps=1e-3, mom=0.01)
        self.cbam3d_fusion = CBAM3d(c, r)
        self.volume_pp = VolumeReduce(c, c)
        self.variant = variant

    def forward(self, d, h):
        d = self.img_enc(d)
        h = self.pts_enc(h)
        a1 = self.cbam3d_fusion.ChannelGate3d(torch.cat([d, h], 1))[..., None, None, None]
        f1 = a1 * d + (1 - a1) * h
        a2 = self.cbam3d_fusion.SpatialGate3d(f1)
        f = a2 * d + (1 - a2) * h
        if self.variant == 'paper':
            f = f + f1
        return self.volume_pp(f)


class BEVTrunk(nn.Module):
    """mmdet ResNet on the BEV map: stem 7x7/2 (no max-pool), BasicBlocks, strides as configured."""

    def __init__(self, cin, base, strides):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, base, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(base)
        c = base
        for i, s in enumerate(strides):
            cout = base * 2 ** i
            setattr(self, f'layer{i + 1}', nn.Sequential(BasicBlock(c, cout, s), BasicBlock(cout, cout)))
            c = cout
        self.n = len(strides)

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        outs = []
        for i in range(self.n):
            x = getattr(self, f'layer{i + 1}')(x)
            outs.append(x)
        return outs


class ConvBN(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, 1, 1, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


class SeparateHead(nn.Module):
    def __init__(self, cin, head_conv, heads, k):
        super().__init__()
        for name, cout in heads.items():
            final = nn.Conv2d(head_conv, cout, k, 1, k // 2)
            if name == 'heatmap':
                nn.init.constant_(final.bias, -2.19)
            setattr(self, name, nn.Sequential(ConvBN(cin, head_conv), final))
        self.names = list(heads)

    def forward(self, x):
        return {n: getattr(self, n)(x) for n in self.names}


class Head(nn.Module):
    def __init__(self, cin, cfg):
        super().__init__()
        strides = cfg['bev_strides']
        self.trunk = BEVTrunk(cin, cfg['bev_base'], strides)
        level = [1]
        for s in strides:
            level.append(level[-1] * s)
        level = [l * 2 if i > 0 else 1 for i, l in enumerate(level)]      # the stem halves
        chans = [cin] + [cfg['bev_base'] * 2 ** i for i in range(len(strides))]
        self.neck = SECONDFPN(chans, level, cfg['bev_neck_out'])
        self.shared_conv = ConvBN(sum(cfg['bev_neck_out']), cfg['share'])
        common = dict(reg=2, height=1, dim=3, rot=2)
        if cfg['velocity']:
            common['vel'] = 2
        self.task_heads = nn.ModuleList(
            SeparateHead(cfg['share'], cfg['head_conv'], dict(heatmap=len(t), **common), cfg['final_kernel'])
            for t in cfg['tasks'])

    def forward(self, x):
        y = self.shared_conv(self.neck([x] + self.trunk(x)))
        return [t(y) for t in self.task_heads]


class Backbone(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.img_backbone = ImageBackbone(cfg['backbone_depth'], cfg['backbone_width'])
        cins = [64, 128, 256, 512] if cfg['backbone_depth'] < 50 else [256, 512, 1024, 2048]
        cins = [c * cfg['backbone_width'] // 64 for c in cins]
        self.img_neck = SECONDFPN(cins, cfg['neck_strides'], cfg['neck_out'])
        self.depth_height_net = DepthHeightNet(sum(cfg['neck_out']), cfg)
        if cfg['mode'] == 'hybrid' and cfg['fusion'] == 'cfs':
            self.depth_height_feature_fuse = CFSFusion(cfg['ctx'], cfg['cfs_r'], cfg['cfs_variant'])


# ----------------------------------------------------------------------------------------------
# lifting: one fixed roadside camera, voxel indices computed once
# ----------------------------------------------------------------------------------------------
def frustum_points(cfg, which):
    """Ego points [bins, fH, fW, 3] of the depth or height frustum for a camera 6.5 m up, pitched
    12 degrees down, 640x360 image, fx = fy = 700, resized to final_dim (bottom crop)."""
    fh_img, fw_img = cfg['final_dim']
    W, H = 640, 360
    r = max(fh_img / H, fw_img / W)
    crop_h = int(H * r) - fh_img
    fh, fw = fh_img // cfg['down'], fw_img // cfg['down']
    u = torch.linspace(0, fw_img - 1, fw, dtype=torch.float64) / r
    v = (torch.linspace(0, fh_img - 1, fh, dtype=torch.float64) + crop_h) / r
    vv, uu = torch.meshgrid(v, u, indexing='ij')
    th = math.radians(12.0)
    c, s = math.cos(th), math.sin(th)
    R = torch.tensor([[0.0, -s, c], [-1.0, 0.0, 0.0], [0.0, -c, -s]], dtype=torch.float64)
    ray = torch.stack([(uu - 320.0) / 700.0, (vv - 180.0) / 700.0, torch.ones_like(uu)], -1) @ R.T
    t = torch.tensor([0.0, 0.0, 6.5], dtype=torch.float64)
    if which == 'depth':
        d = torch.tensor(cfg['depth_bins'], dtype=torch.float64)
        return d[:, None, None, None] * ray[None] + t
    hgt = torch.tensor(cfg['height_bins'], dtype=torch.float64)
    sc = (hgt[:, None, None] - t[2]) / ray[None, ..., 2]
    return sc[..., None] * ray[None] + t


class VoxelPool:
    """Sum pooling of prob x context into the grid with index_add (differentiable in both)."""

    def __init__(self, pts, cfg):
        g = cfg['grid']
        lo = torch.tensor([g['x_bound'][0], g['y_bound'][0], g['z_bound'][0]], dtype=torch.float64)
        st = torch.tensor([g['x_bound'][2], g['y_bound'][2], g['z_bound'][2]], dtype=torch.float64)
        self.dims = cfg['grid_dims']
        nx, ny, nz = self.dims
        nb, fh, fw, _ = pts.shape
        self.hw = fh * fw
        rel = (pts - lo) / st
        ok = torch.isfinite(rel).all(-1)
        idx = torch.where(ok[..., None], rel, torch.full_like(rel, -1.0)).floor().long()
        ok &= ((idx >= 0) & (idx < torch.tensor(self.dims))).all(-1)
        vox = (idx[..., 0] * ny + idx[..., 1]) * nz + idx[..., 2]
        ok, vox = ok.reshape(-1), vox.reshape(-1)
        self.flat = ok.nonzero().squeeze(1)           # (bin, pixel) flat index
        self.pix = self.flat % self.hw
        self.vox = vox[self.flat]
        self.kept = int(self.flat.numel())

    def __call__(self, prob, ctx):
        """prob [B, bins, fH, fW], ctx [B, C, fH, fW] -> [B, C, X, Y, Z]."""
        B, C = prob.shape[0], ctx.shape[1]
        nx, ny, nz = self.dims
        p = prob.flatten(1)[:, self.flat]                          # [B, K]
        c = ctx.flatten(2).transpose(1, 2)[:, self.pix]             # [B, K, C]
        out = prob.new_zeros(B, nx * ny * nz, C).index_add(1, self.vox, p[..., None] * c)
        return out.transpose(1, 2).reshape(B, C, nx, ny, nz)


class CoBEV(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg)
        self.head = Head(cfg['ctx'], cfg)
        self.pool_d = VoxelPool(frustum_points(cfg, 'depth'), cfg) if cfg['mode'] != 'height_only' else None
        self.pool_h = VoxelPool(frustum_points(cfg, 'height'), cfg) if cfg['mode'] != 'depth_only' else None

    def forward(self, img, cam):
        b = self.backbone
        x = b.img_neck(b.img_backbone(img))
        ctx, dl, hl = b.depth_height_net(x, cam)
        dp = dl.softmax(1) if dl is not None else None
        hp = hl.softmax(1) if hl is not None else None
        vols = []
        if dp is not None:
            vols.append(self.pool_d(dp, ctx))
        if hp is not None:
            vols.append(self.pool_h(hp, ctx))
        if len(vols) == 2 and hasattr(b, 'depth_height_feature_fuse'):
            bev = b.depth_height_feature_fuse(*vols)
        else:
            bev = sum(vols).sum(-1).transpose(-1, -2)
        return self.head(bev), dp, hp


# ----------------------------------------------------------------------------------------------
# losses
# ----------------------------------------------------------------------------------------------
def make_targets(cfg, batch, outs_shape, gen, n_obj=6):
    """Gaussian heatmaps with n_obj peaks per task and sample, box targets at the peaks, and a
    bin target for every depth / height cell."""
    (H, W) = outs_shape
    tasks = []
    for t in cfg['tasks']:
        hm = torch.zeros(batch, len(t), H, W)
        ind = torch.randint(0, H * W, (batch, n_obj), generator=gen)
        cls = torch.randint(0, len(t), (batch, n_obj), generator=gen)
        yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing='ij')
        for bi in range(batch):
            for k in range(n_obj):
                cy, cx = divmod(int(ind[bi, k]), W)
                g = torch.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * 1.0 ** 2))
                hm[bi, cls[bi, k]] = torch.maximum(hm[bi, cls[bi, k]], g)
        box = torch.randn(batch, n_obj, 8, generator=gen)
        tasks.append((hm, ind, box))
    return tasks


def gaussian_focal(p, t, alpha, gamma):
    pos = t.eq(1).float()
    pos_loss = (p + 1e-12).log() * (1 - p).pow(alpha) * pos
    neg_loss = (1 - p + 1e-12).log() * p.pow(alpha) * (1 - t).pow(gamma)
    return -(pos_loss + neg_loss).sum()


def bin_bce(prob, bins, weight):
    n = prob.shape[1]
    p = prob.permute(0, 2, 3, 1).reshape(-1, n).clamp(1e-6, 1 - 1e-6)
    t = F.one_hot(bins.reshape(-1), n).float()
    return -(t * p.log() + (1 - t) * (1 - p).log()).sum() * weight / p.shape[0]


def loss_fn(cfg, outs, targets, dp, hp, dbins, hbins):
    total = 0.0
    for o, (hm, ind, box) in zip(outs, targets):
        p = torch.sigmoid(o['heatmap']).clamp(1e-4, 1 - 1e-4)
        npk = max(int(hm.eq(1).sum()), 1)
        total = total + cfg['heatmap_weight'] * gaussian_focal(p, hm, cfg['focal_alpha'], cfg['focal_gamma']) / npk
        maps = torch.cat([o[k] for k in ('reg', 'height', 'dim', 'rot')], 1)
        B, C = maps.shape[:2]
        pred = maps.flatten(2).gather(2, ind[:, None, :].expand(-1, C, -1)).transpose(1, 2)
        total = total + cfg['bbox_weight'] * (pred - box).abs().sum() / ind.numel()
    if cfg['depth_weight'] and dp is not None:
        total = total + bin_bce(dp, dbins, cfg['depth_weight'])
    if cfg['height_weight'] and hp is not None:
        total = total + bin_bce(hp, hbins, cfg['height_weight'])
    return total


# ----------------------------------------------------------------------------------------------
def minor_faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def peak_rss_bytes():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def check_shapes(model, path):
    want = json.load(open(path))
    # cobev keeps no num_batches_tracked (its BatchNorm momentum is fixed)
    have = {k: list(v.shape) for k, v in model.state_dict().items() if not k.endswith('num_batches_tracked')}
    missing = sorted(set(want) - set(have))
    extra = sorted(set(have) - set(want))
    wrong = sorted(k for k in set(want) & set(have) if want[k] != have[k])
    if missing or extra or wrong:
        for k in missing[:20]:
            print('  only in cobev:', k, want[k])
        for k in extra[:20]:
            print('  only in the peer:', k, have[k])
        for k in wrong[:20]:
            print('  shape differs:', k, want[k], have[k])
        sys.exit(f'the peer differs from {path}: {len(missing)} missing, {len(extra)} extra, {len(wrong)} shapes')
    print(f'  every one of the {len(want)} tensors of {path} has its name and shape in the peer')


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--config', required=True, help='a cobev detector config or training config (JSON)')
    ap.add_argument('--batch', type=int, help="default: the training config's, else 4")
    ap.add_argument('--steps', type=int, default=8, help='timed steps (after --warmup)')
    ap.add_argument('--warmup', type=int, default=2)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--lr', type=float, help="default: the training config's, else 2e-3")
    ap.add_argument('--weight-decay', type=float, help="default: the training config's, else 0.01")
    ap.add_argument('--grad-clip', type=float, help="default: the training config's, else 5")
    ap.add_argument('--shapes', help='cobev model-info --shapes output to compare names and shapes with')
    ap.add_argument('--out', help='write the timings here (JSON)')
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(0)
    cfg = load_config(args.config)
    for k, default in (('batch', 4), ('lr', 2e-3), ('weight_decay', 0.01), ('grad_clip', 5.0)):
        if getattr(args, k) is None:
            setattr(args, k, cfg[k] if cfg[k] is not None else default)
    model = CoBEV(cfg)
    n_params = sum(p.numel() for p in model.parameters())
    print(f'{args.config}: {n_params} parameters, batch {args.batch}, {cfg["final_dim"]} input, '
          f'{torch.get_num_threads()} threads, torch {torch.__version__}', flush=True)
    if args.shapes:
        check_shapes(model, args.shapes)
    # Frozen as in cobev: the image stem (frozen_stages >= 0) and a frozen camera norm, both in
    # eval mode and without gradients.
    model.train()
    frozen = []
    bb = model.backbone.img_backbone
    if cfg['frozen_stages'] >= 0:
        frozen += [bb.conv1, bb.bn1]
    for k in range(1, cfg['frozen_stages'] + 1):
        frozen.append(getattr(bb, f'layer{k}'))
    if cfg['camera_norm'] == 'frozen':
        frozen.append(model.backbone.depth_height_net.bn)
    for m in frozen:
        m.eval()
        for p in m.parameters():
            p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    gen = torch.Generator().manual_seed(1)
    h, w = cfg['final_dim']
    img = torch.randn(args.batch, 3, h, w, generator=gen)
    cam = torch.randn(args.batch, 27, generator=gen)
    with torch.no_grad():
        outs, dp, hp = model(img[:1].expand(2, -1, -1, -1), cam[:2])
    hm_hw = outs[0]['heatmap'].shape[2:]
    targets = make_targets(cfg, args.batch, hm_hw, gen)
    fh, fw = h // cfg['down'], w // cfg['down']
    dbins = torch.randint(0, len(cfg['depth_bins']), (args.batch, fh, fw), generator=gen)
    hbins = torch.randint(0, len(cfg['height_bins']), (args.batch, fh, fw), generator=gen)
    steps = []
    for i in range(args.warmup + args.steps):
        f0 = minor_faults()
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        outs, dp, hp = model(img, cam)
        loss = loss_fn(cfg, outs, targets, dp, hp, dbins, hbins)
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        gn = torch.nn.utils.clip_grad_norm_(params, args.grad_clip)
        opt.step()
        t3 = time.perf_counter()
        s = dict(step=i + 1, warmup=i < args.warmup, forward_s=t1 - t0, backward_s=t2 - t1, optimizer_s=t3 - t2,
                 step_s=t3 - t0, minor_faults=minor_faults() - f0, loss=float(loss.detach()), grad_norm=float(gn))
        steps.append(s)
        print(f'  step {i + 1}{" (warm-up)" if s["warmup"] else ""}: forward {s["forward_s"]:.3f} s, backward '
              f'{s["backward_s"]:.3f} s, optimizer {s["optimizer_s"]:.3f} s, {s["minor_faults"]} minor faults, '
              f'loss {s["loss"]:.3f}', flush=True)
    timed = [s for s in steps if not s['warmup']]
    med = {k: statistics.median(s[k] for s in timed) for k in ('forward_s', 'backward_s', 'optimizer_s', 'step_s',
                                                               'minor_faults')}
    res = dict(peer='pytorch', config=args.config, parameters=n_params, batch=args.batch, threads=torch.get_num_threads(),
               torch=torch.__version__, torchvision=torchvision.__version__, python=platform.python_version(),
               cpu=next((l.split(':', 1)[1].strip() for l in open('/proc/cpuinfo') if l.startswith('model name')), '?'),
               kept_points=dict(depth=model.pool_d.kept if model.pool_d else 0,
                                height=model.pool_h.kept if model.pool_h else 0),
               median=med, peak_rss_bytes=peak_rss_bytes(), steps=steps)
    print(f'median of {len(timed)} steps: step {med["step_s"]:.3f} s (forward {med["forward_s"]:.3f}, backward '
          f'{med["backward_s"]:.3f}, optimizer {med["optimizer_s"]:.3f}), {med["minor_faults"]:.0f} minor faults per '
          f'step, peak RSS {peak_rss_bytes() / 2**20:.0f} MiB', flush=True)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        json.dump(res, open(args.out, 'w'), indent=1)


if __name__ == '__main__':
    main()
