"""The state-dict schema of the Co-Occ authors' OpenOccupancy-benchmark checkpoint.

:func:`authors_schema` lists, key and shape, every entry of the state dict that the
authors' model (``projects/configs/coocc_nusc/coocc_multi_r101_openoccupancy.py`` in
Rorisis/Co-Occ @ 2958c304, an mmdet3d 0.17.1 ``COOCC_Ray`` detector) would save, except
those under ``img_backbone.`` (mmdet ResNet-101) and ``img_neck.`` (mmdet3d SECONDFPN),
which come from real mmdet / mmdet3d instances elsewhere. No checkpoint of theirs was
available: the schema is written from the authors' module definitions, read in the
sources cited beside each block (Rorisis/Co-Occ plugin @ c355938e unless said otherwise;
the OpenOccupancy modules the plugin imports but the index lacks are read from
JeffWang987/OpenOccupancy @ 4c6ad86 or, where that repository's copy is missing too,
from verbatim OpenOccupancy copies in other repositories, named where used).

Order: the order the modules register their parameters and buffers, which is the order
``Module.state_dict()`` yields them: ``MVXTwoStageDetector.__init__`` (mmdet3d 0.17.1
``mvx_two_stage.py``) builds ``pts_voxel_layer`` / ``pts_voxel_encoder`` (HardSimpleVFE;
neither has parameters), ``pts_middle_encoder``, ``pts_bbox_head``, ``img_backbone``,
``img_neck``; ``BEVDet.__init__`` (``detectors/bevdepth.py`` L16-L34) then adds
``img_view_transformer`` (the BEV encoder backbone / neck are ``nn.Identity``); and
``COOCC_Ray.__init__`` (``detectors/coocc_ray.py`` L69-L113) ``occ_fuser``,
``semantic_encoder``, ``semantic_neck``, ``sigma_head``, ``rgb_head``. mmcv checkpoints
hold ``{"meta", "state_dict"}`` with these keys, no ``module.`` prefix.

Widths come from our :class:`coocc.config.CoOccConfig` where it has a matching field (so
the schema also describes reduced-width test models); constants of the authors' code stay
literal. Every BatchNorm / SyncBatchNorm contributes weight, bias, running_mean,
running_var and a 0-d num_batches_tracked; GroupNorm only weight and bias. Sparse-conv
weights are spconv 2.3.6's KRSC layout, (out, kz, ky, kx, in): their sparse tensors index
sites (b, z, y, x) (``sparse_lidar_enc.py`` L164-L166).
"""

from __future__ import annotations

from typing import TypeAlias

import torch

from coocc.config import CoOccConfig

Shape: TypeAlias = tuple[int, ...]
Entries: TypeAlias = list[tuple[str, Shape]]

CAM_CHANNELS = 27
"""Length of the DepthNet camera vector (``ViewTransformerLSSBEVDepth.py`` L611, L669-L689):
fx, fy, cx, cy, post-rot 00 01, post-tran 0, post-rot 10 11, post-tran 1, bda 00 01 10 11
22, then the 3×4 [R | t] of camera → LiDAR row by row."""
ASPP_BRANCHES = 5  # 1×1, three dilated 3×3, image pooling (L382-L426)
DCN_GROUPS = 4  # DepthNet's DCN (L524-L532)
DCN_DEFORM_GROUPS = 1  # mmcv DeformConv2dPack default: one offset field
SINUSOID_FREQS = 10  # SinusoidalEncoder(3, 0, 10, True).scales (nerf_mlp.py L45, L188)
LIDAR_STAGES = 3  # SparseLiDAREnc8x: conv1..conv3, each stride 2 (L137-L153)


# --- primitive layers ---------------------------------------------------------------------


def _bn(prefix: str, c: int) -> Entries:
    """nn.BatchNorm{1,2,3}d / nn.SyncBatchNorm (mmcv ``SyncBN``, abbreviation ``bn``)."""
    return [
        (f"{prefix}.weight", (c,)),
        (f"{prefix}.bias", (c,)),
        (f"{prefix}.running_mean", (c,)),
        (f"{prefix}.running_var", (c,)),
        (f"{prefix}.num_batches_tracked", ()),
    ]


def _gn(prefix: str, c: int) -> Entries:
    """nn.GroupNorm (affine)."""
    return [(f"{prefix}.weight", (c,)), (f"{prefix}.bias", (c,))]


def _conv(prefix: str, cout: int, cin: int, kernel: Shape, *, bias: bool) -> Entries:
    """nn.Conv{2,3}d: weight (out, in, *k), then bias when present."""
    out: Entries = [(f"{prefix}.weight", (cout, cin, *kernel))]
    if bias:
        out.append((f"{prefix}.bias", (cout,)))
    return out


def _linear(prefix: str, cout: int, cin: int, *, bias: bool = True) -> Entries:
    out: Entries = [(f"{prefix}.weight", (cout, cin))]
    if bias:
        out.append((f"{prefix}.bias", (cout,)))
    return out


def _spconv(prefix: str, cout: int, cin: int, *, bias: bool) -> Entries:
    """spconv 2.x SubMConv3d / SparseConv3d, kernel 3: KRSC weight (out, kz, ky, kx, in)
    (spconv >= 2.2 stores every algorithm's weight KRSC; 1.x stored (kz, ky, kx, in, out));
    spconv's own default is bias=True."""
    out: Entries = [(f"{prefix}.weight", (cout, 3, 3, 3, cin))]
    if bias:
        out.append((f"{prefix}.bias", (cout,)))
    return out


# --- img_view_transformer: ViewTransformerLiftSplatShootVoxel ------------------------------


def _mmdet_basic_block(prefix: str, c: int) -> Entries:
    # mmdet 2.14 resnet.py BasicBlock(c, c): conv1, bn1 (add_module), conv2, bn2; no
    # downsample at equal width and stride 1.
    return [
        *_conv(f"{prefix}.conv1", c, c, (3, 3), bias=False),
        *_bn(f"{prefix}.bn1", c),
        *_conv(f"{prefix}.conv2", c, c, (3, 3), bias=False),
        *_bn(f"{prefix}.bn2", c),
    ]


def _aspp(prefix: str, c: int) -> Entries:
    # ViewTransformerLSSBEVDepth.py @ c355938e L351-L365 (_ASPPModule: atrous_conv, bn) and
    # L382-L426 (ASPP(c, c): aspp1 1×1, aspp2..4 3×3 dilation 6 / 12 / 18,
    # global_avg_pool = [AdaptiveAvgPool2d, conv, bn, ReLU], conv1 5c → c, bn1);
    # forward L428-L444 concatenates (aspp1, aspp2, aspp3, aspp4, pooled).
    out: Entries = []
    for i, k in enumerate((1, 3, 3, 3), start=1):
        out += _conv(f"{prefix}.aspp{i}.atrous_conv", c, c, (k, k), bias=False)
        out += _bn(f"{prefix}.aspp{i}.bn", c)
    out += _conv(f"{prefix}.global_avg_pool.1", c, c, (1, 1), bias=False)
    out += _bn(f"{prefix}.global_avg_pool.2", c)
    out += _conv(f"{prefix}.conv1", c, ASPP_BRANCHES * c, (1, 1), bias=False)
    out += _bn(f"{prefix}.bn1", c)
    return out


def _dcn(prefix: str, c: int) -> Entries:
    # ViewTransformerLSSBEVDepth.py L524-L532: build_conv_layer(type='DCN', c → c, k3,
    # groups=4) = mmcv 1.4.0 DeformConv2dPack: its own weight (no bias: DeformConv2d
    # asserts bias=False), then conv_offset (Conv2d c → 2·3·3, bias, zero-initialised).
    return [
        (f"{prefix}.weight", (c, c // DCN_GROUPS, 3, 3)),
        *_conv(f"{prefix}.conv_offset", DCN_DEFORM_GROUPS * 2 * 3 * 3, c, (3, 3), bias=True),
    ]


def _cam_mlp(prefix: str, cin: int, c: int) -> Entries:
    # ViewTransformerLSSBEVDepth.py L455-L469: Mlp(cin, c, c) = fc1, act, drop1, fc2, drop2.
    return [*_linear(f"{prefix}.fc1", c, cin), *_linear(f"{prefix}.fc2", c, c)]


def _se(prefix: str, c: int) -> Entries:
    # ViewTransformerLSSBEVDepth.py L480-L486: SELayer: conv_reduce, conv_expand (1×1, bias).
    return [
        *_conv(f"{prefix}.conv_reduce", c, c, (1, 1), bias=True),
        *_conv(f"{prefix}.conv_expand", c, c, (1, 1), bias=True),
    ]


def _depth_net(prefix: str, cin: int, mid: int, context: int, depth: int) -> Entries:
    # ViewTransformerLSSBEVDepth.py L495-L538: DepthNet(in, mid, context, depth, 27);
    # forward L540-L549 returns cat([depth logits, context]).
    out: Entries = [
        *_conv(f"{prefix}.reduce_conv.0", mid, cin, (3, 3), bias=True),  # L499-L507
        *_bn(f"{prefix}.reduce_conv.1", mid),
        *_conv(f"{prefix}.context_conv", context, mid, (1, 1), bias=True),  # L508-L512
        *_bn(f"{prefix}.bn", CAM_CHANNELS),  # L514: BatchNorm1d(27)
        *_cam_mlp(f"{prefix}.depth_mlp", CAM_CHANNELS, mid),  # L515
        *_se(f"{prefix}.depth_se", mid),  # L516
        *_cam_mlp(f"{prefix}.context_mlp", CAM_CHANNELS, mid),  # L517
        *_se(f"{prefix}.context_se", mid),  # L518
    ]
    # depth_conv L519-L538: 3 BasicBlocks, ASPP, DCN, 1×1 → D (bias).
    for i in range(3):
        out += _mmdet_basic_block(f"{prefix}.depth_conv.{i}", mid)
    out += _aspp(f"{prefix}.depth_conv.3", mid)
    out += _dcn(f"{prefix}.depth_conv.4", mid)
    out += _conv(f"{prefix}.depth_conv.5", depth, mid, (1, 1), bias=True)
    return out


def _view_transformer(prefix: str, cfg: CoOccConfig) -> Entries:
    cam = cfg.camera
    # ViewTransformerLSSBEVDepth.py L108 (create_frustum): D = len(arange(*dbound)).
    depth = int(torch.arange(*cam.depth_bins, dtype=torch.float).numel())
    # L106-L107: fH, fW = input_size // downsample; downsample = 16, the default (L66), as
    # the config passes none; our feature_stride is the matching field.
    fh, fw = (s // cam.feature_stride for s in cam.image_size)
    # numC_input = 512, the default (L66): SECONDFPN's 4 × 128 outputs. DepthNet's mid
    # width is numC_input too (L617); ours is depthnet_channels.
    cin = 4 * cam.fpn_channels
    return [
        # ViewTransformerLSSBEVDepth.py L81-L83: dx, bx, nx = nn.Parameter(requires_grad=
        # False) of gen_dx_bx (L21-L25), one entry per axis; L90 / L104-L115: frustum, an
        # nn.Parameter (D, fH, fW, 3) of (u, v, d). All four are in the state dict.
        (f"{prefix}.dx", (3,)),
        (f"{prefix}.bx", (3,)),
        (f"{prefix}.nx", (3,)),
        (f"{prefix}.frustum", (depth, fh, fw, 3)),
        # L94 registers depth_net (a Conv2d); ViewTransformerLSSBEVDepth L617 replaces it
        # in place by the DepthNet (same position); depth_aggregation_net is None (L619-
        # L621, use_voxel_net=False); ViewTransformerLSSVoxel.py L14-L30 adds no modules.
        *_depth_net(f"{prefix}.depth_net", cin, cam.depthnet_channels, cam.channels, depth),
    ]


# --- pts_middle_encoder: SparseLiDAREnc8x ---------------------------------------------------


def _sparse_basic_block(prefix: str, c: int) -> Entries:
    # OpenOccupancy sparse_lidar_enc.py @ 4c6ad86 L40-L53: net = SparseSequential(SubM,
    # norm, ReLU, SubM, norm): net.0, net.1, net.3, net.4; convs without bias.
    return [
        *_spconv(f"{prefix}.net.0", c, c, bias=False),
        *_bn(f"{prefix}.net.1", c),
        *_spconv(f"{prefix}.net.3", c, c, bias=False),
        *_bn(f"{prefix}.net.4", c),
    ]


def _sparse_lidar_enc8x(prefix: str, cin: int, base: int, cout: int) -> Entries:
    # OpenOccupancy sparse_lidar_enc.py @ 4c6ad86 L123-L158 (identical class in Co-Occ's
    # occformer/voxel_encoder/sparse_lidar_enc.py @ 5d939e5; the copy coocc/voxel_encoder
    # imports at c355938e is not in the index). Config L128-L135: input_channel 4, base 16,
    # out 128, norm SyncBN.
    out: Entries = [
        # L132-L135: conv_input = SubMConv3d(cin, base, 3) (spconv default bias=True),
        # GroupNorm(16, base), ReLU.
        *_spconv(f"{prefix}.conv_input.0", base, cin, bias=True),
        *_gn(f"{prefix}.conv_input.1", base),
    ]
    width = base
    for i in range(1, LIDAR_STAGES + 1):
        # L137-L153: conv{i} = [post_act_block (L17-L36: SparseConv3d k3 s2 p1, no bias;
        # norm; ReLU), SparseBasicBlock × 2], width doubling.
        nxt = base * 2**i
        out += _spconv(f"{prefix}.conv{i}.0.0", nxt, width, bias=False)
        out += _bn(f"{prefix}.conv{i}.0.1", nxt)
        out += _sparse_basic_block(f"{prefix}.conv{i}.1", nxt)
        out += _sparse_basic_block(f"{prefix}.conv{i}.2", nxt)
        width = nxt
    # L155-L158: conv_out = SubMConv3d(8·base, out, 3) (bias=True), GroupNorm(16, out), ReLU.
    out += _spconv(f"{prefix}.conv_out.0", cout, width, bias=True)
    out += _gn(f"{prefix}.conv_out.1", cout)
    return out


# --- pts_bbox_head: OccHead --------------------------------------------------------------


def _occ_head(prefix: str, cfg: CoOccConfig) -> Entries:
    # dense_heads/occ_head.py @ c355938e L16-L146; config L157-L177: in_channels = [256] ×
    # 4, out_channel = 17, cascade_ratio 4, sample_from_voxel / _img True, norm SyncBN;
    # conv_cfg default Conv3d with bias=False (L25) for every voxel conv, the last ones too.
    dec = cfg.decoder
    c_in = dec.fpn_channels
    levels = len(dec.stage_channels)
    classes = cfg.grid.num_classes + 1
    mid = c_in // 2  # L104
    out: Entries = []
    refine = dec.refine and dec.cascade_ratio != 1  # L62-L63 (sample_from_voxel is True)
    if refine:
        # L64: fine input = 128 (voxel features, hard-coded: = mid) + 64 (image, L76).
        fine_in = mid
        if dec.sample_from_image:
            img = 4 * cfg.camera.fpn_channels  # hard-coded 512: the SECONDFPN output
            # L66-L70: img_mlp_0 = Conv2d(512, 128, 1) (bias), GroupNorm(16, 128), ReLU.
            out += _conv(f"{prefix}.img_mlp_0.0", mid, img, (1, 1), bias=True)
            out += _gn(f"{prefix}.img_mlp_0.1", mid)
            # L71-L75: img_mlp = Linear(128, 64), GroupNorm(16, 64), ReLU.
            out += _linear(f"{prefix}.img_mlp.0", mid // 2, mid)
            out += _gn(f"{prefix}.img_mlp.1", mid // 2)
            fine_in += mid // 2
        # L78-L83: fine_mlp = Linear(192, 64), GroupNorm(16, 64), ReLU, Linear(64, 17);
        # its input is cat([voxel sample, image sample]) (forward L220, L235, L237).
        out += _linear(f"{prefix}.fine_mlp.0", mid // 2, fine_in)
        out += _gn(f"{prefix}.fine_mlp.1", mid // 2)
        out += _linear(f"{prefix}.fine_mlp.3", classes, mid // 2)
    for i in range(levels):
        # L102-L110: occ_convs[i] = conv 3³ 256 → 128, norm, ReLU.
        out += _conv(f"{prefix}.occ_convs.{i}.0", mid, c_in, (3, 3, 3), bias=False)
        out += _bn(f"{prefix}.occ_convs.{i}.1", mid)
    # L113-L119: occ_pred_conv = 1×1 128 → 64, norm, ReLU, 1×1 64 → 17 (no bias).
    out += _conv(f"{prefix}.occ_pred_conv.0", mid // 2, mid, (1, 1, 1), bias=False)
    out += _bn(f"{prefix}.occ_pred_conv.1", mid // 2)
    out += _conv(f"{prefix}.occ_pred_conv.3", classes, mid // 2, (1, 1, 1), bias=False)
    # L123-L132 (soft_weights=True): 1×1 128 → 64, norm, ReLU, 1×1 64 → num_level (no bias).
    out += _conv(f"{prefix}.voxel_soft_weights.0", mid // 2, mid, (1, 1, 1), bias=False)
    out += _bn(f"{prefix}.voxel_soft_weights.1", mid // 2)
    out += _conv(f"{prefix}.voxel_soft_weights.3", levels, mid // 2, (1, 1, 1), bias=False)
    # class_weights (L137) and point_cloud_range (L50) are plain tensor attributes.
    return out


# --- occ_fuser: BiFuser_N -----------------------------------------------------------------


def _bifuser_n(prefix: str, c: int, k: int) -> Entries:
    # fuser/bifuser_n.py @ c355938e L23-L30: con_enc = Conv3d(4c → 2c, 3, no bias),
    # BatchNorm3d(2c) (PyTorch defaults: norm_cfg is unused), ReLU, Conv3d(2c → c),
    # BatchNorm3d(c), ReLU; its input is cat([camera, lidar, lidar·ω, camera·ω′]) (L172).
    # L32-L36: knn_enc = Linear(k·c → c) (bias), ReLU: one gate for both directions.
    return [
        *_conv(f"{prefix}.con_enc.0", 2 * c, 4 * c, (3, 3, 3), bias=False),
        *_bn(f"{prefix}.con_enc.1", 2 * c),
        *_conv(f"{prefix}.con_enc.3", c, 2 * c, (3, 3, 3), bias=False),
        *_bn(f"{prefix}.con_enc.4", c),
        *_linear(f"{prefix}.knn_enc.0", c, k * c),
    ]


# --- semantic_encoder: CustomResNet3D; semantic_neck: FPN3D ---------------------------------


def _resnet3d(prefix: str, cin: int, widths: tuple[int, ...], blocks: int) -> Entries:
    # OpenOccupancy backbones/resnet3d.py (Co-Occ's coocc/backbones/resnet3d.py and
    # OpenOccupancy's own copy are not in the index; read from the verbatim copy in
    # Toytiny/RadarOcc @ b64a209). CustomResNet3D L105-L160 (depth 18: 2 BasicBlocks a
    # stage, block_strides [1, 2, 2, 2]); config L142-L149: n_input_channels 128,
    # block_inplanes [128, 256, 512, 1024], norm SyncBN.
    out: Entries = [
        # L138-L143: input_proj = Conv3d(cin, w0, 1, no bias), norm, ReLU.
        *_conv(f"{prefix}.input_proj.0", widths[0], cin, (1, 1, 1), bias=False),
        *_bn(f"{prefix}.input_proj.1", widths[0]),
    ]
    prev = widths[0]
    for i, w in enumerate(widths):
        stride = 1 if i == 0 else 2
        for b in range(blocks):
            # L34-L46: BasicBlock = conv1 (3³, stride), bn1, conv2, bn2, downsample.
            p = f"{prefix}.layers.{i}.{b}"
            c0 = prev if b == 0 else w
            out += _conv(f"{p}.conv1", w, c0, (3, 3, 3), bias=False)
            out += _bn(f"{p}.bn1", w)
            out += _conv(f"{p}.conv2", w, w, (3, 3, 3), bias=False)
            out += _bn(f"{p}.bn2", w)
            if b == 0 and (stride != 1 or prev != w):
                # _make_layer L171-L194 (shortcut 'B'): downsample = conv1x1x1(stride), norm.
                out += _conv(f"{p}.downsample.0", w, prev, (1, 1, 1), bias=False)
                out += _bn(f"{p}.downsample.1", w)
        prev = w
    return out


def _fpn3d(prefix: str, widths: tuple[int, ...], c: int) -> Entries:
    # OpenOccupancy necks/fpn3d.py (read from the verbatim copy in haomo-ai/Cam4DOcc @
    # 4a26872) L13-L66: lateral_convs[i] = Sequential(ConvModule(Ci → c, 1, bias=False)),
    # fpn_convs[i] = Sequential(ConvModule(c → c, 3, bias=False)); mmcv ConvModule holds
    # `conv` then the norm under its abbreviation (`bn` for SyncBN, config L150-L156).
    # All lateral_convs precede all fpn_convs (two ModuleLists, L45-L46).
    out: Entries = []
    for i, w in enumerate(widths):
        out += _conv(f"{prefix}.lateral_convs.{i}.0.conv", c, w, (1, 1, 1), bias=False)
        out += _bn(f"{prefix}.lateral_convs.{i}.0.bn", c)
    for i in range(len(widths)):
        out += _conv(f"{prefix}.fpn_convs.{i}.0.conv", c, c, (3, 3, 3), bias=False)
        out += _bn(f"{prefix}.fpn_convs.{i}.0.bn", c)
    return out


# --- sigma_head / rgb_head: utils/nerf_mlp.py MLP -------------------------------------------


def _nerf_mlp(prefix: str, cin: int, cout: int, depth: int, width: int) -> Entries:
    # utils/nerf_mlp.py @ 427deefe (the only version in the index) MLP L15-L63 with
    # skip_layer=None: hidden_layers (ModuleList, L44) of Linear(cin → width) then
    # Linear(width → width) (L49-L56); posi_encoder = SinusoidalEncoder(3, 0, 10) (L45),
    # registered between them: a persistent buffer `scales` = tensor([2**0 .. 2**9]),
    # int64 (L188-L190), unused by forward; output_layer Linear(width → cout) (L57-L60).
    out: Entries = []
    c = cin
    for i in range(depth):
        out += _linear(f"{prefix}.hidden_layers.{i}", width, c)
        c = width
    out.append((f"{prefix}.posi_encoder.scales", (SINUSOID_FREQS,)))
    out += _linear(f"{prefix}.output_layer", cout, c)
    return out


# --- the detector -----------------------------------------------------------------------


def authors_schema(cfg: CoOccConfig) -> dict[str, Shape]:
    """Key → shape of every state-dict entry of the authors' ``COOCC_Ray`` model except
    ``img_backbone.*`` and ``img_neck.*``, in registration order, for ``cfg`` (the
    ``openocc-r101`` preset is their ``coocc_multi_r101_openoccupancy.py``)."""
    c = cfg.camera.channels  # numC_Trans = 128 (config L57)
    lid, dec = cfg.lidar, cfg.decoder
    widths = tuple(dec.stage_channels)
    entries: Entries = [
        # config L128-L135; MVXTwoStageDetector.__init__ registers it first with params.
        *_sparse_lidar_enc8x(
            "pts_middle_encoder", lid.point_feature_count, lid.base_channels, lid.channels
        ),
        # config L157-L177; registered next, before img_backbone / img_neck (omitted).
        *_occ_head("pts_bbox_head", cfg),
        # BEVDet.__init__ (bevdepth.py L22); config L113-L121.
        *_view_transformer("img_view_transformer", cfg),
        # coocc_ray.py L80; config L136-L141 (knum 2).
        *_bifuser_n("occ_fuser", c, cfg.fusion.k),
        # coocc_ray.py L82; config L142-L149.
        *_resnet3d("semantic_encoder", c, widths, dec.blocks_per_stage),
        # coocc_ray.py L83; config L150-L156 (FPN3D, out 256).
        *_fpn3d("semantic_neck", widths, dec.fpn_channels),
    ]
    if cfg.render.enabled:
        # coocc_ray.py L111-L113 (use_rendering=True, config L92): input_dim=128 (= numC_
        # Trans, hard-coded), net_width 256 (the MLP default), net_depth 1 and 3.
        width = cfg.render.head_width
        entries += _nerf_mlp("sigma_head", c, 1, cfg.render.density_hidden_layers, width)
        entries += _nerf_mlp("rgb_head", c, 3, cfg.render.colour_hidden_layers, width)
    schema = dict(entries)
    if len(schema) != len(entries):
        raise AssertionError("authors_schema: a key is listed twice")
    return schema
