#!/usr/bin/env python3
"""Writes the PyTorch files `cobev import` is tested on (tests/fixtures/import/, see its README).

Usage (CPU, torch and torchvision only; no mmcv / mmdet / mmdet3d / pytorch-lightning):

    python scripts/make_reference_checkpoint.py \
        --fixtures tests/fixtures/reference --out tests/fixtures/import

What it writes, with torch.save (the zip format, pickle protocol 2, as torch >= 1.6 and
PyTorch-Lightning 1.5 write them):

* `cobev_visfuser.ckpt`: a Lightning checkpoint of the released CoBEV model
  (`models/cobev.py`: `LSSFPNHD3D` + `BEVHeightHead`, VisFuser hard-wired) for a small config.
  Its image backbone holds the `resnet` fixture's stem..layer2, its `depth_height_net` the
  `depth_height_net` fixture, its `depth_height_feature_fuse` the `fusion` fixture's
  `vis_fuser`, so module outputs can be checked against the fixtures' outputs.
* `cobev_cfs.ckpt`: the ablation model (`models/cobev_ablations.py`, `fusion_method='cbam'` →
  `CFSFusion`) of the same config, filler values.
* `bevheight.ckpt`: BEVHeight (`models/bev_height.py`: `LSSFPN` with `height_net` and one
  `frustum` buffer), filler values.
* `cobev_state_dict.pth`: `cobev_cfs.ckpt`'s weights as `torch.save(model.state_dict())`
  writes them (no `model.` prefix, no hyper-parameters).
* `broken.ckpt`: `cobev_cfs.ckpt` with one key removed and one tensor of the wrong shape.
* `resnet18.pth`: the state_dict of `torchvision.models.resnet18()` (the real module, so the
  real key set), stem (`conv1`, `bn1`) from the `resnet` fixture, filler elsewhere.
* `tensor_layouts.pth`: views (offset, transposed, permuted, strided, broadcast) of one storage
  next to contiguous copies, and f16 / bf16 / f64 / i64 / u8 tensors.
* `unsupported_dtype.pth`: a state_dict with an int32 tensor.

The official classes cannot be imported without mmcv, mmdet and mmdet3d (and their CUDA ops),
so the state_dicts are built here with the official key names and shapes. Where each name comes
from (CoBEV at 2b1d463, BEVHeight at dfc9cba, mmdet 2.19, mmdet3d 0.18.1):

* `model.`: the LightningModule's `self.model = CoBEVAblations(...)` (exps/dair-v2x/
  cobev_r50_128x128.py:207; the other exps the same with `CoBEV` / `BEVHeight`).
* `backbone.` / `head.`: `models/cobev.py:20-21` (`self.backbone = LSSFPNHD3D(...)`,
  `self.head = BEVHeightHead(...)`).
* `backbone.voxel_size`, `voxel_coord`, `voxel_num`, `frustum_depth`, `frustum_height`: the
  registered buffers of `layers/backbones/lss_fpn_hd3d.py:320-333`; their values are computed
  below with the official code (`create_frustum_depth` / `create_frustum_height`, lines 355-398,
  copied).  BEVHeight: `voxel_*` and one `frustum` (`layers/backbones/lss_fpn.py:279-291`).
* `backbone.img_backbone.`: mmdet `ResNet` (`lss_fpn_hd3d.py:337`); its keys are torchvision's
  without `fc` (conv1, bn1, layerN.M.convK / bnK, layerN.0.downsample.{0,1}), taken here from
  `torchvision.models.resnet18()`.
* `backbone.img_neck.`: mmdet3d `SECONDFPN` (`lss_fpn_hd3d.py:338`): `deblocks.i.0.weight`
  (Conv2d for stride < 1, ConvTranspose2d otherwise, no bias) and `deblocks.i.1.*` (BN).
* `backbone.depth_height_net.`: `DepthHeightNet` (`lss_fpn_hd3d.py:170-289`, built at line 339): the
  fixture's keys, which are the module's own state_dict keys.
* `backbone.depth_height_feature_fuse.`: `VisFuser(80, 80)` (line 341) or, in
  `lss_fpn_hd3d_ablations.py:347-348`, `CFSFusion(80, 80)`; the fixture's keys.
  The official code writes the literal 80, which equals `output_channels` in every released
  config; this small config has 12 context channels (the `fusion` fixture's), so 12 here.
* `backbone.height_net.` (BEVHeight): `HeightNet` (`lss_fpn.py:161-250`): DepthHeightNet's
  context and height parts under the same names.
* `head.trunk.`, `head.neck.`: mmdet `ResNet` / mmdet3d `SECONDFPN` built in
  `layers/heads/bev_height_head.py:75-79` (`del self.trunk.maxpool`).
* `head.shared_conv.{conv,bn}.`, `head.task_heads.T.<head>.{0.conv,0.bn,1}.`: mmdet3d
  `CenterHead` / `SeparateHead` (`ConvModule` names its layers `conv` and `bn`; with a norm its
  conv has no bias; the last conv of each head has one). Heads in order reg, height, dim, rot,
  vel, heatmap (`common_heads` + heatmap). `share_conv_channel` and `head_conv` are the
  defaults 64 that BEVHeightHead uses.

Filler: tensors no fixture provides are views of three shared random pools (one per value
range), contiguous slices where they fit and overlapping strided views where they do not, so a
file stays small: torch.save writes each storage once, with every view's offset and strides.
The values are random but repeat; only the fixture modules' outputs are compared.
"""

import argparse
import collections
import json
import math
import os
import struct

import numpy as np
import torch
import torchvision

# The small config: the fixtures' module sizes (depth_height_net: in 32, mid 32, 16 depth and 8
# height bins; fusion: 12 channels), the rest as small as the project's `configs/tiny.json`.
FINAL_DIM = (96, 160)
DOWNSAMPLE = 16
D_BOUND = [2.0, 66.0, 4.0]
HEIGHT_BOUND = [0.0, 3.0, 8]
X_BOUND, Y_BOUND, Z_BOUND = [0, 51.2, 1.6], [-25.6, 25.6, 1.6], [-1, 3, 2]
CONTEXT = 12
NECK_OUT = [8, 8, 8, 8]
BEV_BASE = 16
BEV_NECK_OUT = [8, 8, 8, 8]
HEAD_CONV = 64  # SeparateHead's default head_conv and CenterHead's share_conv_channel
CLASSES = ['car', 'truck', 'construction_vehicle', 'bus', 'trailer', 'barrier', 'motorcycle',
           'bicycle', 'pedestrian', 'traffic_cone']
TASKS = [
    dict(num_class=1, class_names=['car']),
    dict(num_class=2, class_names=['truck', 'construction_vehicle']),
    dict(num_class=2, class_names=['bus', 'trailer']),
    dict(num_class=1, class_names=['barrier']),
    dict(num_class=2, class_names=['motorcycle', 'bicycle']),
    dict(num_class=2, class_names=['pedestrian', 'traffic_cone']),
]
COMMON_HEADS = dict(reg=(2, 2), height=(1, 2), dim=(3, 2), rot=(2, 2), vel=(2, 2))


def read_safetensors(path):
    """A safetensors file as {name: torch tensor} (the format is an 8-byte header length, a
    JSON header and the raw little-endian data)."""
    dtypes = {'F32': np.float32, 'F64': np.float64, 'I64': np.int64, 'I32': np.int32,
              'I16': np.int16, 'U8': np.uint8}
    with open(path, 'rb') as f:
        n = struct.unpack('<Q', f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for k, v in header.items():
        if k == '__metadata__':
            continue
        a, b = v['data_offsets']
        arr = np.frombuffer(data[a:b], dtype=dtypes[v['dtype']]).reshape(v['shape'])
        out[k] = torch.from_numpy(arr.copy())
    return out


class Filler:
    """Views of shared random pools (see the module docs)."""

    def __init__(self, seed, size=4096):
        g = torch.Generator().manual_seed(seed)
        self.g = g
        self.pools = {
            'normal': torch.randn(size, generator=g) * 0.05,   # conv / linear weights, biases
            'scale': torch.rand(size, generator=g) + 0.5,      # BN weight, running_var: [0.5, 1.5)
            'shift': torch.randn(size, generator=g) * 0.2,     # BN bias, running_mean
        }
        self.counts = torch.randint(100, 100000, (1024,), generator=g, dtype=torch.int64)
        self.next_count = 0

    def view(self, shape, pool='normal'):
        base = self.pools[pool]
        n = base.numel()
        numel = math.prod(shape)
        if numel <= n:
            off = int(torch.randint(0, n - numel + 1, (1,), generator=self.g))
            return base[off:off + numel].view(shape)
        strides = [13, 5, 3, 1][-len(shape):] if len(shape) <= 4 else [1] * len(shape)
        reach = sum((d - 1) * s for d, s in zip(shape, strides))
        if reach >= n:
            strides = [1] * len(shape)
            reach = sum(d - 1 for d in shape)
        off = int(torch.randint(0, n - reach, (1,), generator=self.g))
        return base.as_strided(shape, strides, off)

    def count(self):
        """A `num_batches_tracked`: a 0-d view of an int64 pool."""
        i = self.next_count % self.counts.numel()
        self.next_count += 1
        return self.counts[i]


def bn(prefix, c, fill):
    return {
        prefix + '.weight': fill.view((c,), 'scale'),
        prefix + '.bias': fill.view((c,), 'shift'),
        prefix + '.running_mean': fill.view((c,), 'shift'),
        prefix + '.running_var': fill.view((c,), 'scale'),
        prefix + '.num_batches_tracked': fill.count(),
    }


def fill_like(names_shapes, fill):
    """Filler for a list of (name, shape, dtype) entries, by what the name says."""
    out = {}
    for k, shape, dtype in names_shapes:
        if k.endswith('num_batches_tracked'):
            out[k] = fill.count()
        elif k.endswith(('running_var',)) or (k.endswith('.weight') and len(shape) == 1):
            out[k] = fill.view(tuple(shape), 'scale')
        elif k.endswith('running_mean') or (k.endswith('.bias') and '.bn' in k):
            out[k] = fill.view(tuple(shape), 'shift')
        else:
            out[k] = fill.view(tuple(shape))
    return out


def resnet18_keys():
    """(name, shape, dtype) of torchvision's resnet18 = mmdet ResNet(depth=18) plus `fc`."""
    sd = torchvision.models.resnet18(weights=None).state_dict()
    return [(k, list(v.shape), v.dtype) for k, v in sd.items()]


def secondfpn(prefix, in_channels, out_channels, strides, fill):
    """mmdet3d SECONDFPN: deblocks.i = (Conv2d k=s=1/stride | ConvTranspose2d k=s=stride, BN)."""
    out = {}
    for i, (cin, cout, s) in enumerate(zip(in_channels, out_channels, strides)):
        if s >= 1:  # build_upsample_layer(deconv): weight [in, out, k, k]
            k = int(s)
            out[f'{prefix}.deblocks.{i}.0.weight'] = fill.view((cin, cout, k, k))
        else:  # build_conv_layer: weight [out, in, k, k]
            k = int(round(1 / s))
            out[f'{prefix}.deblocks.{i}.0.weight'] = fill.view((cout, cin, k, k))
        out.update(bn(f'{prefix}.deblocks.{i}.1', cout, fill))
    return out


def mmdet_resnet_basic(prefix, in_channels, base, blocks, strides, fill):
    """mmdet ResNet with BasicBlocks (BEV trunk; its maxpool has no parameters)."""
    out = {f'{prefix}.conv1.weight': fill.view((base, in_channels, 7, 7))}
    out.update(bn(f'{prefix}.bn1', base, fill))
    inplanes = base
    for s, (n, stride) in enumerate(zip(blocks, strides)):
        planes = base * 2 ** s
        for b in range(n):
            p = f'{prefix}.layer{s + 1}.{b}'
            cin = inplanes if b == 0 else planes
            out[p + '.conv1.weight'] = fill.view((planes, cin, 3, 3))
            out.update(bn(p + '.bn1', planes, fill))
            out[p + '.conv2.weight'] = fill.view((planes, planes, 3, 3))
            out.update(bn(p + '.bn2', planes, fill))
            if b == 0 and (stride != 1 or inplanes != planes):
                out[p + '.downsample.0.weight'] = fill.view((planes, inplanes, 1, 1))
                out.update(bn(p + '.downsample.1', planes, fill))
        inplanes = planes
    return out


def center_head(fill, in_channels):
    """BEVHeightHead's CenterHead part: shared_conv and one SeparateHead per task."""
    out = {'head.shared_conv.conv.weight': fill.view((HEAD_CONV, in_channels, 3, 3))}
    out.update(bn('head.shared_conv.bn', HEAD_CONV, fill))
    for t, task in enumerate(TASKS):
        heads = dict(COMMON_HEADS)
        heads['heatmap'] = (task['num_class'], 2)
        for name, (classes, _num_conv) in heads.items():
            p = f'head.task_heads.{t}.{name}'
            out[p + '.0.conv.weight'] = fill.view((HEAD_CONV, HEAD_CONV, 3, 3))
            out.update(bn(p + '.0.bn', HEAD_CONV, fill))
            out[p + '.1.weight'] = fill.view((classes, HEAD_CONV, 3, 3))
            out[p + '.1.bias'] = fill.view((classes,))
    return out


def bev_head(fill):
    out = mmdet_resnet_basic('head.trunk', CONTEXT, BEV_BASE, [2, 2, 2], [1, 2, 2], fill)
    trunk_channels = [BEV_BASE * 2 ** i for i in range(3)]
    out.update(secondfpn('head.neck', [CONTEXT] + trunk_channels, BEV_NECK_OUT, [1, 2, 4, 8], fill))
    out.update(center_head(fill, sum(BEV_NECK_OUT)))
    return out


# --- Official buffer code (lss_fpn_hd3d.py:320-333, 355-398; lss_fpn.py:309-330), copied. ---

def voxel_buffers():
    rows = [X_BOUND, Y_BOUND, Z_BOUND]
    return {
        'backbone.voxel_size': torch.Tensor([row[2] for row in rows]),
        'backbone.voxel_coord': torch.Tensor([row[0] + row[2] / 2.0 for row in rows]),
        'backbone.voxel_num': torch.LongTensor([(row[1] - row[0]) / row[2] for row in rows]),
    }


def create_frustum_height(height_bound):
    ogfH, ogfW = FINAL_DIM
    fH, fW = ogfH // DOWNSAMPLE, ogfW // DOWNSAMPLE
    alpha = 1.5
    d_coords = np.arange(height_bound[2]) / height_bound[2]
    d_coords = np.power(d_coords, alpha)
    d_coords = height_bound[0] + d_coords * (height_bound[1] - height_bound[0])
    d_coords = torch.tensor(d_coords, dtype=torch.float).view(-1, 1, 1).expand(-1, fH, fW)
    D, _, _ = d_coords.shape
    x_coords = torch.linspace(0, ogfW - 1, fW, dtype=torch.float).view(1, 1, fW).expand(D, fH, fW)
    y_coords = torch.linspace(0, ogfH - 1, fH, dtype=torch.float).view(1, fH, 1).expand(D, fH, fW)
    paddings = torch.ones_like(d_coords)
    return torch.stack((x_coords, y_coords, d_coords, paddings), -1)


def create_frustum_depth():
    ogfH, ogfW = FINAL_DIM
    fH, fW = ogfH // DOWNSAMPLE, ogfW // DOWNSAMPLE
    d_coords = torch.arange(*D_BOUND, dtype=torch.float).view(-1, 1, 1).expand(-1, fH, fW)
    D, _, _ = d_coords.shape
    x_coords = torch.linspace(0, ogfW - 1, fW, dtype=torch.float).view(1, 1, fW).expand(D, fH, fW)
    y_coords = torch.linspace(0, ogfH - 1, fH, dtype=torch.float).view(1, fH, 1).expand(D, fH, fW)
    paddings = torch.ones_like(d_coords)
    return torch.stack((x_coords, y_coords, d_coords, paddings), -1)


# --- Lightning checkpoint layout (pytorch-lightning 1.5.10, CheckpointConnector.dump_checkpoint) ---

def backbone_conf(net_conf_key, extra=None):
    conf = {
        'x_bound': X_BOUND, 'y_bound': Y_BOUND, 'z_bound': Z_BOUND,
        'd_bound': D_BOUND if net_conf_key == 'depth_height_net_conf' else HEIGHT_BOUND,
        'final_dim': FINAL_DIM, 'output_channels': CONTEXT, 'downsample_factor': DOWNSAMPLE,
        'img_backbone_conf': dict(type='ResNet', depth=18, frozen_stages=0, out_indices=[0, 1, 2, 3],
                                  norm_eval=False,
                                  init_cfg=dict(type='Pretrained', checkpoint='torchvision://resnet18')),
        'img_neck_conf': dict(type='SECONDFPN', in_channels=[64, 128, 256, 512],
                              upsample_strides=[0.25, 0.5, 1, 2], out_channels=NECK_OUT),
        net_conf_key: dict(in_channels=sum(NECK_OUT), mid_channels=32),
    }
    if net_conf_key == 'depth_height_net_conf':
        conf['height_bound'] = HEIGHT_BOUND
    conf.update(extra or {})
    return conf


def head_conf():
    pc_range = [X_BOUND[0], Y_BOUND[0], Z_BOUND[0], X_BOUND[1], Y_BOUND[1], Z_BOUND[1]]
    voxel = [X_BOUND[2] / 4, Y_BOUND[2] / 4, Z_BOUND[1] - Z_BOUND[0]]
    return {
        'bev_backbone_conf': dict(type='ResNet', in_channels=CONTEXT, depth=18, num_stages=3,
                                  strides=(1, 2, 2), dilations=(1, 1, 1), out_indices=[0, 1, 2],
                                  norm_eval=False, base_channels=BEV_BASE),
        'bev_neck_conf': dict(type='SECONDFPN', in_channels=[CONTEXT, 16, 32, 64],
                              upsample_strides=[1, 2, 4, 8], out_channels=BEV_NECK_OUT),
        'tasks': TASKS,
        'common_heads': COMMON_HEADS,
        'bbox_coder': dict(type='CenterPointBBoxCoder', post_center_range=[0.0, -61.2, -10.0, 122.4, 61.2, 10.0],
                           max_num=500, score_threshold=0.1, out_size_factor=4, voxel_size=voxel,
                           pc_range=pc_range, code_size=9),
        'train_cfg': dict(point_cloud_range=pc_range, grid_size=[128, 128, 1], voxel_size=voxel,
                          out_size_factor=4, dense_reg=1, gaussian_overlap=0.1, max_objs=500,
                          min_radius=2, code_weights=[1.0] * 8 + [0.5, 0.5]),
        'test_cfg': dict(post_center_limit_range=[0.0, -61.2, -10.0, 122.4, 61.2, 10.0],
                         max_per_img=500, max_pool_nms=False, min_radius=[4, 12, 10, 1, 0.85, 0.175],
                         score_threshold=0.1, out_size_factor=4, voxel_size=voxel, nms_type='circle',
                         pre_max_size=1000, post_max_size=83, nms_thr=0.2),
        'in_channels': sum(BEV_NECK_OUT),
        'loss_cls': dict(type='GaussianFocalLoss', reduction='mean'),
        'loss_bbox': dict(type='L1Loss', reduction='mean', loss_weight=0.25),
        'gaussian_overlap': 0.1,
        'min_radius': 2,
    }


def metadata_for(keys):
    """A state_dict's `_metadata` (module path → {'version': …}), as Module.state_dict() sets it."""
    meta = collections.OrderedDict()
    meta[''] = {'version': 1}
    for k in keys:
        parts = k.split('.')[:-1]
        for i in range(1, len(parts) + 1):
            meta.setdefault('.'.join(parts[:i]), {'version': 2 if 'bn' in parts[i - 1] else 1})
    return meta


def lightning_checkpoint(state_dict, hparams, fill, epoch=24, global_step=3000):
    sd = collections.OrderedDict(('model.' + k, v) for k, v in state_dict.items())
    sd._metadata = metadata_for(sd.keys())
    names = [k for k, v in sd.items() if v.is_floating_point() and 'running_' not in k]
    # AdamW state for the first parameters only (the rest would only make the file larger).
    state = {}
    for i, k in enumerate(names[:3]):
        shape = tuple(sd[k].shape)
        state[i] = {'step': torch.tensor(float(global_step)), 'exp_avg': fill.view(shape),
                    'exp_avg_sq': fill.view(shape, 'scale')}
    lr = 2e-4 / 64 * 8
    return {
        'epoch': epoch,
        'global_step': global_step,
        'pytorch-lightning_version': '1.5.10',
        'state_dict': sd,
        'loops': {'fit_loop': {'state_dict': {}, 'epoch_loop.state_dict': {'_batches_that_stepped': global_step},
                               'epoch_progress': {'total': {'ready': epoch + 1, 'started': epoch + 1,
                                                            'processed': epoch, 'completed': epoch},
                                                  'current': {'ready': epoch + 1, 'started': epoch + 1,
                                                              'processed': epoch, 'completed': epoch}}}},
        'callbacks': {"ModelCheckpoint{'monitor': None, 'mode': 'min', 'every_n_train_steps': 0, "
                      "'every_n_epochs': 5, 'train_time_interval': None, 'save_on_train_epoch_end': True}":
                      {'monitor': None, 'best_model_score': None, 'best_model_path': '', 'current_score': None,
                       'dirpath': './outputs/cobev/checkpoints', 'best_k_models': {},
                       'kth_best_model_path': '', 'kth_value': torch.tensor(float('inf')),
                       'last_model_path': './outputs/cobev/checkpoints/last.ckpt'}},
        'optimizer_states': [{'state': state, 'param_groups': [{
            'lr': lr * 0.01, 'betas': (0.9, 0.999), 'eps': 1e-08, 'weight_decay': 1e-07,
            'amsgrad': False, 'maximize': False, 'foreach': None, 'capturable': False,
            'differentiable': False, 'fused': None, 'initial_lr': lr,
            'params': list(range(len(names)))}]}],
        'lr_schedulers': [{'milestones': collections.Counter({19: 1, 23: 1}), 'gamma': 0.1,
                           'base_lrs': [lr], 'last_epoch': epoch + 1, 'verbose': False,
                           '_step_count': epoch + 2, '_get_lr_called_within_step': False,
                           '_last_lr': [lr * 0.01]}],
        'hparams_name': 'kwargs',
        'hyper_parameters': hparams,
    }


def trainer_hparams():
    """The Trainer arguments the exps pass on through **vars(args) (a few of them)."""
    return {'gpus': 1, 'accelerator': 'ddp', 'precision': 32, 'max_epochs': 100, 'seed': 0,
            'profiler': 'simple', 'deterministic': False, 'gradient_clip_val': 5,
            'limit_val_batches': 0, 'num_sanity_val_steps': 0, 'enable_checkpointing': True,
            'evaluate': False, 'ckpt_path': None, 'batch_size_per_device': 8,
            'default_root_dir': './outputs/cobev', 'eval_interval': 1,
            'data_root': 'data/dair-v2x-i/', 'class_names': CLASSES,
            'ida_aug_conf': {'final_dim': FINAL_DIM, 'H': 1080, 'W': 1920, 'bot_pct_lim': (0.0, 0.0),
                             'cams': ['CAM_FRONT'], 'Ncams': 1}}


# --- The files ---

def image_backbone(fill, fixture=None):
    """mmdet ResNet-18 under backbone.img_backbone (torchvision's keys without fc)."""
    out = {}
    for k, shape, dtype in resnet18_keys():
        if k.startswith('fc.'):
            continue
        if fixture is not None and k in fixture:
            out['backbone.img_backbone.' + k] = fixture[k]
        else:
            out.update({'backbone.img_backbone.' + k: v for k, v in fill_like([(k, shape, dtype)], fill).items()})
    return out


def fixture_module(fixture, prefix, new_prefix, fill=None):
    """A fixture module's tensors under `new_prefix` (filler of the same shapes with `fill`)."""
    entries = [(k[len(prefix):], list(v.shape), v.dtype) for k, v in fixture.items()
               if k.startswith(prefix)]
    if fill is None:
        return {new_prefix + k: fixture[prefix + k] for k, _, _ in entries}
    return {new_prefix + k: v for k, v in fill_like(entries, fill).items()}


def cobev_state_dict(fx, fusion, fill, real):
    """The CoBEV state_dict: `real` = embed the fixtures, else filler of the same shapes."""
    sd = voxel_buffers()
    sd['backbone.frustum_depth'] = create_frustum_depth()
    sd['backbone.frustum_height'] = create_frustum_height(HEIGHT_BOUND)
    sd.update(image_backbone(fill, fx['resnet'] if real else None))
    sd.update(secondfpn('backbone.img_neck', [64, 128, 256, 512], NECK_OUT, [0.25, 0.5, 1, 2], fill))
    dhn = fixture_module(fx['depth_height_net'], '', 'backbone.depth_height_net.', None if real else fill)
    # context_conv: the fixture's 8 output channels, then 4 more (this config has 12).
    w, b = dhn['backbone.depth_height_net.context_conv.weight'], dhn['backbone.depth_height_net.context_conv.bias']
    dhn['backbone.depth_height_net.context_conv.weight'] = torch.cat([w, fill.view((4,) + tuple(w.shape[1:]))], 0)
    dhn['backbone.depth_height_net.context_conv.bias'] = torch.cat([b, fill.view((4,))], 0)
    sd.update(dhn)
    sd.update(fixture_module(fx['fusion'], fusion + '.', 'backbone.depth_height_feature_fuse.',
                             None if real else fill))
    sd.update(bev_head(fill))
    return sd


def bevheight_state_dict(fx, fill):
    sd = voxel_buffers()
    sd['backbone.frustum'] = create_frustum_height(HEIGHT_BOUND)
    sd.update(image_backbone(fill))
    sd.update(secondfpn('backbone.img_neck', [64, 128, 256, 512], NECK_OUT, [0.25, 0.5, 1, 2], fill))
    keep = ('reduce_conv.', 'context_conv.', 'bn.', 'height_mlp.', 'height_se.', 'context_mlp.',
            'context_se.', 'height_conv.', 'height_layer.')
    entries = [(k, list(v.shape), v.dtype) for k, v in fx['depth_height_net'].items() if k.startswith(keep)]
    entries = [(k, [CONTEXT] + s[1:] if k.startswith('context_conv.') else s, d) for k, s, d in entries]
    sd.update({'backbone.height_net.' + k: v for k, v in fill_like(entries, fill).items()})
    sd.update(bev_head(fill))
    return sd


def save(obj, path):
    torch.save(obj, path)
    print('wrote %s (%.0f kB)' % (path, os.path.getsize(path) / 1e3))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--fixtures', default='tests/fixtures/reference')
    ap.add_argument('--out', default='tests/fixtures/import')
    a = ap.parse_args()
    torch.manual_seed(0)
    os.makedirs(a.out, exist_ok=True)
    fx = {m: read_safetensors(os.path.join(a.fixtures, m, 'weights.safetensors'))
          for m in ('resnet', 'depth_height_net', 'fusion')}
    p = lambda name: os.path.join(a.out, name)
    hp_cobev = dict(trainer_hparams(), backbone_conf=backbone_conf('depth_height_net_conf'), head_conf=head_conf())

    fill = Filler(1)
    save(lightning_checkpoint(cobev_state_dict(fx, 'vis_fuser', fill, real=True), hp_cobev, fill),
         p('cobev_visfuser.ckpt'))

    hp_abl = dict(hp_cobev, backbone_conf=backbone_conf('depth_height_net_conf', {'fusion_method': 'cbam'}))
    fill = Filler(2)
    cfs = cobev_state_dict(fx, 'cfs_fusion', fill, real=False)
    save(lightning_checkpoint(cfs, hp_abl, fill), p('cobev_cfs.ckpt'))

    # The same weights as `torch.save(model.state_dict())` writes them: no Lightning wrapper,
    # no `model.` prefix, no hyper-parameters.
    plain = collections.OrderedDict(cfs)
    plain._metadata = metadata_for(plain.keys())
    save(plain, p('cobev_state_dict.pth'))

    broken = dict(cfs)
    del broken['backbone.depth_height_net.depth_se.conv_reduce.bias']
    broken['head.task_heads.2.dim.1.weight'] = fill.view((4, HEAD_CONV, 3, 3))
    save(lightning_checkpoint(broken, hp_abl, fill), p('broken.ckpt'))

    hp_bh = dict(trainer_hparams(), backbone_conf=backbone_conf('height_net_conf'), head_conf=head_conf())
    fill = Filler(3)
    save(lightning_checkpoint(bevheight_state_dict(fx, fill), hp_bh, fill), p('bevheight.ckpt'))

    # torchvision: the real module's state_dict (OrderedDict with _metadata), values replaced.
    sd = torchvision.models.resnet18(weights=None).state_dict()
    fill = Filler(4)
    for k in list(sd.keys()):
        if k.startswith(('conv1.', 'bn1.')):
            sd[k] = fx['resnet'][k]
        else:
            sd[k] = fill_like([(k, list(sd[k].shape), sd[k].dtype)], fill)[k]
    save(sd, p('resnet18.pth'))

    g = torch.Generator().manual_seed(5)
    base = torch.randn(4096, generator=g)
    views = {
        'offset': base[100:160].view(3, 4, 5),
        'transposed': base[:60].view(6, 10).t(),
        'permuted': base[:120].view(2, 3, 4, 5).permute(3, 1, 0, 2),
        'strided': base.as_strided((8, 6, 3), (101, 7, 2), 33),
        'broadcast': base[:5].view(1, 5).expand(4, 5),
        'scalar': base[7],
    }
    layouts = collections.OrderedDict()
    for k, v in views.items():
        layouts[k + '.view'] = v
        layouts[k + '.copy'] = v.contiguous().clone()
    layouts['f16'] = (torch.randn(3, 4, generator=g) * 3).to(torch.float16)
    layouts['bf16'] = (torch.randn(3, 4, generator=g) * 3).to(torch.bfloat16)
    layouts['f64'] = torch.randn(2, 5, generator=g, dtype=torch.float64)
    layouts['i64'] = torch.arange(-3, 9, dtype=torch.int64).view(3, 4)
    layouts['u8'] = torch.arange(250, 256, dtype=torch.uint8)
    layouts['empty'] = torch.zeros(0, 3)
    save(layouts, p('tensor_layouts.pth'))
    # The expected values of the f16 / bf16 / f64 / i64 / u8 entries, as float64 lists.
    expected = {k: layouts[k].to(torch.float64).flatten().tolist() for k in ('f16', 'bf16', 'f64', 'i64', 'u8')}
    with open(p('tensor_layouts.json'), 'w') as f:
        json.dump(expected, f, indent=1)
        f.write('\n')

    save({'conv1.weight': torch.zeros(2, 3), 'counts': torch.arange(4, dtype=torch.int32)},
         p('unsupported_dtype.pth'))


if __name__ == '__main__':
    main()
