"""Kernel and category totals of a profiler trace: a hand-made GPU trace with known sums, a real CPU trace."""

import gzip
import json
import os

import jax
import jax.numpy as jnp
import pytest

from experiments.lib import cli, trace_reader
from experiments.analysis import profile_trace

GPU, HOST = 7, 1


def _trace():
  meta = [
    dict(ph='M', pid=GPU, name='process_name', args=dict(name='/device:GPU:0')),
    dict(ph='M', pid=HOST, name='process_name', args=dict(name='/host:CPU')),
    dict(ph='M', pid=GPU, tid=1, name='thread_name', args=dict(name='Stream #7(Compute)')),
    dict(ph='M', pid=GPU, tid=2, name='thread_name', args=dict(name='XLA Ops')),
    dict(ph='M', pid=GPU, tid=3, name='thread_name', args=dict(name='XLA Modules')),
  ]
  k = lambda name, dur, tid=1, pid=GPU: dict(ph='X', pid=pid, tid=tid, ts=0.0, dur=dur, name=name)
  kernels = [
    k('sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32_f32_nhwckrsc_nhwc', 100.0),
    k('sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32_f32_nhwckrsc_nhwc', 100.0),
    k('sm90_xmma_dgrad_implicit_gemm_bf16bf16', 60.0),
    k('nvjet_tst_128x256_64x4_1x2_h_bz_coopA_NNT', 50.0),
    k('loop_add_fusion_3', 30.0),
    k('input_reduce_fusion', 20.0),
    k('transpose_2', 15.0),
    k('some_custom_kernel', 25.0),
  ]
  derived = [k('cudnn-conv.1', 200.0, tid=2), k('jit_train_step', 400.0, tid=3)]  # repeats, not kernels
  host = [k('PjitFunction(train_step)', 1000.0, tid=9, pid=HOST)]
  return dict(traceEvents=meta + kernels + derived + host)


def test_kernel_table_sums_stream_kernels_only():
  rows = trace_reader.kernel_table(_trace())
  by = {r['name']: r for r in rows}
  assert len(rows) == 7  # derived lines and host events left out
  fprop = by['sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32_f32_nhwckrsc_nhwc']
  assert fprop['total_us'] == 200.0 and fprop['calls'] == 2 and fprop['category'] == 'convolution'
  assert rows[0] is fprop  # longest first
  assert by['nvjet_tst_128x256_64x4_1x2_h_bz_coopA_NNT']['category'] == 'matmul'
  assert by['loop_add_fusion_3']['category'] == 'xla fusion'
  assert by['input_reduce_fusion']['category'] == 'reduction'
  assert by['transpose_2']['category'] == 'copy/transpose'
  assert by['some_custom_kernel']['category'] == 'other'


def test_category_table_shares_and_per_step_format():
  cats = {c['category']: c for c in trace_reader.category_table(trace_reader.kernel_table(_trace()))}
  total = 400.0
  assert cats['convolution']['total_us'] == 260.0
  assert cats['convolution']['share'] == pytest.approx(260.0 / total)
  assert sum(c['share'] for c in cats.values()) == pytest.approx(1.0)
  text = trace_reader.format_tables(trace_reader.kernel_table(_trace()), top=3, steps=2)
  assert 'device kernel time 0.20 ms per step (2 step(s) traced)' in text
  assert 'convolution' in text and '65.0%' in text  # 260 of 400 us
  assert 'some_custom_kernel' not in text  # only the top 3 kernels are listed


def test_find_trace_and_cli(tmp_path, capsys):
  run = tmp_path / 'plugins' / 'profile' / 'run1'
  run.mkdir(parents=True)
  with gzip.open(run / 'host.trace.json.gz', 'wt') as f:
    json.dump(_trace(), f)
  assert trace_reader.find_trace(str(tmp_path)) == str(run / 'host.trace.json.gz')
  cli.call(profile_trace, [str(tmp_path), '--top=2'])
  assert 'convolution' in capsys.readouterr().out
  with pytest.raises(FileNotFoundError, match='no \\*.trace.json.gz'):
    cli.call(profile_trace, [str(tmp_path / 'nothing')])
  with pytest.raises(ValueError, match='--steps must be >= 1'):
    cli.call(profile_trace, [str(tmp_path), '--steps=0'])


def test_cpu_trace_has_no_device_timeline(tmp_path):
  f = jax.jit(lambda x: jnp.tanh(x @ x).sum())
  x = jnp.ones((64, 64))
  f(x).block_until_ready()
  with jax.profiler.trace(str(tmp_path)):
    f(x).block_until_ready()
  trace = trace_reader.load_events(str(tmp_path))
  assert any(e.get('ph') == 'X' for e in trace['traceEvents'])
  with pytest.raises(ValueError, match='no device timeline.*Profile on an accelerator'):
    trace_reader.kernel_table(trace)
  assert os.path.isfile(trace_reader.find_trace(str(tmp_path)))
