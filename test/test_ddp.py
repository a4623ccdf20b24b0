"""DDP for real at world size 2: two gloo processes on this CPU train the tokenizer through the shared loop.

Checked: after a few steps both ranks hold identical weights; each rank read a disjoint shard of the training
windows; only rank 0 wrote checkpoints; rerunning with more steps resumes the step count.
"""
from __future__ import annotations

import json
import os
import socket

import torch
import torch.multiprocessing as mp
from sample_paths import SAMPLE_DATASET

TINY = dict(width=32, heads=2, stem_depth=1, encoder_depth=1, decoder_depth=1, code_dim=8, context_codebook=64,
            dynamics_codebook=64, refine_channels=8, restart_every=0, reference=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, out: str, steps: int, record: str) -> None:
    os.environ.update({'RANK': str(rank), 'WORLD_SIZE': str(world), 'LOCAL_RANK': str(rank),
                       'MASTER_ADDR': '127.0.0.1', 'MASTER_PORT': str(port)})
    torch.set_num_threads(1)
    from rodyn_ros.config import load_config
    from rodyn_ros.data.clip_dataset import ClipDataset
    from rodyn_ros.model import checkpoint as ckpt
    from rodyn_ros.train import reconstruction

    reads, saves = [], []
    original_init, original_get, original_save = ClipDataset.__init__, ClipDataset.__getitem__, ckpt.save

    def init(self, path, context_frames=2, future_frames=8, split='train', *args, **kw):
        original_init(self, path, context_frames, future_frames, split, *args, **kw)
        self.recorded_split = split

    def get(self, i):   # instrumentation: which windows this rank read (training split only)
        if self.recorded_split == 'train':
            reads.append((int(self.windows[i].episode), int(self.windows[i].start)))
        return original_get(self, i)

    def save(prefix, *args, **kw):
        saves.append(str(prefix))
        return original_save(prefix, *args, **kw)

    ClipDataset.__init__, ClipDataset.__getitem__, ckpt.save = init, get, save
    cfg = load_config(reconstruction.TokenizerRunConfig, overrides={
        **{f'model.{k}': v for k, v in TINY.items()}, 'train.steps': steps, 'train.batch_size': 2,
        'train.val_every': 100, 'train.ckpt_every': 2, 'train.log_every': 1, 'train.warmup_steps': 1,
        'train.device': 'cpu'})
    summary = reconstruction.train(cfg, SAMPLE_DATASET, out, progress=False)
    torch.save({k: v.detach().clone() for k, v in summary['model'].state_dict().items()},
               f'{record}.rank{rank}.pt')
    with open(f'{record}.rank{rank}.json', 'w') as f:
        json.dump({'reads': reads, 'saves': saves, 'step': summary['step']}, f)


def _run(tmp_path, steps: int, tag: str) -> list[dict]:
    record = str(tmp_path / tag)
    mp.start_processes(_worker, args=(2, _free_port(), str(tmp_path / 'run'), steps, record), nprocs=2,
                       join=True, start_method='spawn')
    return [json.loads((tmp_path / f'{tag}.rank{r}.json').read_text()) for r in range(2)]


def test_two_gloo_ranks_train_identical_weights_on_disjoint_shards_and_resume(tmp_path):
    first = _run(tmp_path, 3, 'a')
    w0, w1 = (torch.load(tmp_path / f'a.rank{r}.pt') for r in range(2))
    assert set(w0) == set(w1)
    for k in w0:
        # exact: both ranks (1 thread each) apply the same all-reduced gradient to the same weights, elementwise;
        # DDP's promise is replicas in lockstep, bit for bit
        assert torch.equal(w0[k], w1[k]), k
    reads0, reads1 = ({tuple(x) for x in r['reads']} for r in first)
    assert reads0 and reads1 and not reads0 & reads1         # disjoint shards of the training windows
    assert first[0]['saves'] and not first[1]['saves']       # only rank 0 wrote files
    from rodyn_ros.model import checkpoint as ckpt

    assert ckpt.read_meta(tmp_path / 'run' / 'last', 'tokenizer')['extra']['step'] == 3
    second = _run(tmp_path, 5, 'b')
    assert [r['step'] for r in second] == [5, 5]
    log = [json.loads(line) for line in (tmp_path / 'run' / 'log.jsonl').read_text().splitlines()]
    assert [r['step'] for r in log if r['event'] == 'train'] == [1, 2, 3, 4, 5]   # resumed at 4
    assert [r['world'] for r in log if r['event'] == 'start'] == [2]
