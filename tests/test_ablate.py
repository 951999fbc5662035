"""experiments.ablate: variants, shared demos, time budget, resumption and the study's table."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from experiments import ablate
from experiments.lib import pipeline
from experiments.configs import tiny


def _rate(successes: int, trials: int) -> dict:
  r = successes / trials
  return {'rate': r, 'ci95': [max(0.0, r - 0.1), min(1.0, r + 0.1)], 'successes': successes, 'trials': trials}


class FakePipeline:
  """Stands in for pipeline.reproduce / run_collect: records each call, writes a report like the real one."""

  def __init__(self, pause_first_call_of=()):
    self.calls, self.collects = [], []
    self.pause = set(pause_first_call_of)

  def collect(self, task, out, num_episodes, num_envs, seed, demo_style='scripted'):
    self.collects.append((task, out, num_episodes, seed))
    os.makedirs(out, exist_ok=True)
    return {}

  def reproduce(self, config, task, workdir, *, dataset=None, time_limit_s=None, **kw):
    chunk = int(config.model.chunk_size)
    self.calls.append(
      {
        'chunk': chunk,
        'cvae': bool(config.model.use_cvae),
        'workdir': workdir,
        'config_backbone': config.get('backbone_weights', ''),
        'dataset': dataset,
        'time_limit_s': time_limit_s,
        'kw': kw,
      }
    )
    name = os.path.basename(workdir)
    if name in self.pause:
      self.pause.discard(name)
      return {'status': 'paused', 'report': None}
    # success grows with chunk size so the table's order can be checked
    report = {
      'task': task,
      'train': {
        'final_step': 20,
        'best_val_loss': 0.5 / chunk,
        'complete': True,
        'last_val': {'loss': 0.5 / chunk, 'prior_l1': 0.25 / chunk},
      },
      'eval': {
        'temporal_agg': {
          'num_envs': 10,
          'success': _rate(min(chunk, 10), 10),
          'strict_success': _rate(min(chunk, 10) // 2, 10),
        },
        'open_loop': {'num_envs': 10, 'success': _rate(min(chunk, 10) - 1, 10), 'strict_success': None},
      },
      'paired': {'paper_metric': {'mcnemar_exact_p': 0.5}},
    }
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, 'report.json'), 'w') as f:
      json.dump(report, f)
    return {'status': 'done', 'report': report}


@pytest.fixture
def fake(monkeypatch):
  fp = FakePipeline(pause_first_call_of=('chunk_10',))
  monkeypatch.setattr(pipeline, 'reproduce', fp.reproduce)
  monkeypatch.setattr(pipeline, 'run_collect', fp.collect)
  return fp


def test_chunk_size_study_shares_demos_resumes_and_tabulates(tmp_path, fake):
  wd = str(tmp_path / 'ab')
  cfg = tiny.get_config()
  out = ablate.ablate(cfg, 'transfer_cube', 'chunk_size', wd, values=(1, 10), eval_envs=10, num_episodes=4)
  # demos collected once, into WORKDIR/data, and passed to every variant
  assert fake.collects == [('transfer_cube', os.path.join(wd, 'data'), 4, 0)]
  assert [c['chunk'] for c in fake.calls] == [1, 10]
  assert all(c['dataset'] == os.path.join(wd, 'data') for c in fake.calls)
  assert [c['workdir'] for c in fake.calls] == [
    os.path.join(wd, 'chunk_size', 'chunk_1'),
    os.path.join(wd, 'chunk_size', 'chunk_10'),
  ]
  assert all(c['kw']['eval_envs'] == 10 for c in fake.calls)
  assert cfg.model.chunk_size == 20  # the caller's config is not modified
  # the chunk-10 variant paused: the study says so and its row is not a result
  assert out['status'] == 'paused'
  rows = {r['variant']: r for r in out['summary']['variants']}
  assert rows['chunk_10']['status'] == 'paused' and 'eval' not in rows['chunk_10']
  md = open(os.path.join(wd, 'chunk_size.md')).read()
  assert '| chunk_10 | not done' in md

  # the rerun continues: the same command finishes the study
  out = ablate.ablate(cfg, 'transfer_cube', 'chunk_size', wd, values=(1, 10), eval_envs=10, num_episodes=4)
  assert out['status'] == 'done' and len(fake.calls) == 4
  s = json.load(open(os.path.join(wd, 'chunk_size.json')))
  assert s['field'] == 'model.chunk_size' and s['paper_finding'] == ablate.STUDIES['chunk_size']['paper']
  assert [r['value'] for r in s['variants']] == [1, 10]
  assert s['variants'][1]['eval']['temporal_agg']['success']['successes'] == 10
  assert s['variants'][1]['paired_mcnemar_p'] == 0.5
  md = open(os.path.join(wd, 'chunk_size.md')).read()
  assert (
    '| chunk_1 | 10.0 % [0.0, 20.0] (1/10) | 0.0 % [0.0, 10.0] (0/10) | 0.0 % [0.0, 10.0] (0/10) | n/a | 0.5 | 0.25 | 20 |'
    in md
  )
  assert 'not comparable between CVAE on and off' in md
  assert '| chunk_10 | 100.0 % [90.0, 100.0] (10/10)' in md
  assert os.path.getsize(os.path.join(wd, 'chunk_size.png')) > 1000


def test_cvae_study_turns_the_encoder_off_and_uses_the_given_demos(tmp_path, fake):
  data = tmp_path / 'demos'
  data.mkdir()
  out = ablate.ablate(tiny.get_config(), 'insertion', 'cvae', str(tmp_path / 'ab'), dataset=str(data))
  assert fake.collects == []
  assert [c['cvae'] for c in fake.calls] == [True, False]
  assert [os.path.basename(c['workdir']) for c in fake.calls] == ['cvae_on', 'cvae_off']
  assert all(c['dataset'] == str(data) for c in fake.calls)
  assert out['status'] == 'done'


def test_time_limit_is_shared_and_a_spent_budget_starts_nothing(tmp_path, fake):
  wd = str(tmp_path / 'ab')
  out = ablate.ablate(tiny.get_config(), 'transfer_cube', 'chunk_size', wd, values=(1,), time_limit_s=120.0)
  assert 0 < fake.calls[0]['time_limit_s'] <= 120.0
  out = ablate.ablate(
    tiny.get_config(), 'transfer_cube', 'chunk_size', wd, values=(1, 50), time_limit_s=ablate.MIN_CALL_S / 2
  )
  # chunk_1 has its report, so it is summarised again; chunk_50 is not started with 15 s left
  assert [c['chunk'] for c in fake.calls] == [1, 1]
  assert out['status'] == 'paused'
  assert [r['status'] for r in out['summary']['variants']] == ['done', 'pending']


def test_bad_input_is_refused_with_a_clear_message(tmp_path):
  with pytest.raises(ValueError, match='unknown study'):
    ablate.parse_values('dropout', None)
  with pytest.raises(ValueError, match='integers'):
    ablate.parse_values('chunk_size', '1,ten')
  with pytest.raises(ValueError, match='>= 1'):
    ablate.parse_values('chunk_size', '0,10')
  with pytest.raises(ValueError, match='repeats'):
    ablate.parse_values('chunk_size', '10,10')
  with pytest.raises(ValueError, match='true/false'):
    ablate.parse_values('cvae', 'yes')
  assert ablate.parse_values('cvae', 'off,on') == (False, True)
  assert ablate.parse_values('chunk_size', None) == (1, 10, 50, 100)
  with pytest.raises(FileNotFoundError, match='collect demos first'):
    ablate.ablate(
      tiny.get_config(), 'transfer_cube', 'cvae', str(tmp_path / 'x'), dataset=str(tmp_path / 'missing')
    )


def test_command_line_refuses_bad_values_before_any_work(tmp_path):
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  wd = tmp_path / 'ab'
  p = subprocess.run(
    [
      sys.executable,
      '-m',
      'experiments.ablate',
      '--study=chunk_size',
      '--values=0,10',
      f'--pipeline.workdir={wd}',
    ],
    cwd=root,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert p.returncode == 2, p.stderr
  assert 'error: chunk sizes must be >= 1, got 0.' in p.stderr
  assert not wd.exists()  # nothing was collected or written


def test_pretraining_runs_once_and_every_variant_starts_from_its_backbone(tmp_path, fake, monkeypatch):
  pretrains = []

  def run_pretrain(config, dataset_dir, out, pretrain_config):
    pretrains.append((dataset_dir, out, int(pretrain_config.steps)))
    return None

  monkeypatch.setattr(pipeline, 'run_pretrain', run_pretrain)
  wd = str(tmp_path / 'ab')
  cfg = tiny.get_config()
  ablate.ablate(cfg, 'transfer_cube', 'cvae', wd, pretrain_steps=7, num_episodes=4)
  backbone = os.path.join(wd, 'backbone.npz')
  assert pretrains == [(os.path.join(wd, 'data'), backbone, 7)]
  assert [c['cvae'] for c in fake.calls] == [True, False]
  assert all(c['config_backbone'] == backbone for c in fake.calls)
  assert all('pretrain_steps' not in c['kw'] for c in fake.calls)  # the variants do not pretrain again
  assert cfg.backbone_weights == ''  # the caller's config is not modified
  # without pretraining the variants keep the config's backbone
  ablate.ablate(cfg, 'transfer_cube', 'cvae', str(tmp_path / 'ab2'), num_episodes=4)
  assert [c['config_backbone'] for c in fake.calls[2:]] == ['', '']


def test_pretraining_settings_are_checked_before_any_work(tmp_path, fake):
  cfg = tiny.get_config()
  with pytest.raises(ValueError, match='>= 0'):
    ablate.ablate(cfg, 'transfer_cube', 'cvae', str(tmp_path / 'a'), pretrain_steps=-1)
  cfg.backbone_weights = str(tmp_path / 'resnet18.pth')
  with pytest.raises(ValueError, match='both choose the starting backbone'):
    ablate.ablate(cfg, 'transfer_cube', 'cvae', str(tmp_path / 'b'), pretrain_steps=10)
  assert fake.collects == [] and fake.calls == []
  assert not (tmp_path / 'a').exists() and not (tmp_path / 'b').exists()
