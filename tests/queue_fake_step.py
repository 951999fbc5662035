"""A cheap stand-in for a long command, for tests/test_queue.py: `units` of `unit_s` seconds of work.

  python tests/queue_fake_step.py --name=N --workdir=W --units=6 --unit_s=0.2 [--time_limit_s=S]
      [--no_resume] [--fail] [--ignore_limit]

Progress is kept in W/progress.json after every unit (a rerun continues, unless --no_resume: then the
units must all run in one call). With --time_limit_s it stops before a unit would end past the limit
and exits 3 (paused); SIGINT saves and exits 130; done: exit 0 and W/result.json. Also writes a
"checkpoint" W/checkpoints/state.bin, an array W/big.npz, W/metrics.jsonl and W/plot.png, and appends
"start N" / "end N" to W/../order.txt.
"""

import argparse
import json
import os
import sys
import time


def main() -> int:
  p = argparse.ArgumentParser()
  p.add_argument('--name', required=True)
  p.add_argument('--workdir', required=True)
  p.add_argument('--units', type=int, default=4)
  p.add_argument('--unit_s', type=float, default=0.2)
  p.add_argument('--time_limit_s', type=float, default=None)
  p.add_argument('--no_resume', action='store_true')
  p.add_argument('--fail', action='store_true')
  a = p.parse_args()
  t0 = time.time()
  os.makedirs(os.path.join(a.workdir, 'checkpoints'), exist_ok=True)
  with open(os.path.join(os.path.dirname(os.path.abspath(a.workdir)), 'order.txt'), 'a') as f:
    f.write(f'start {a.name}\n')
  if a.fail:
    print(f'{a.name}: something went wrong (a fake failure)', file=sys.stderr, flush=True)
    return 1
  path = os.path.join(a.workdir, 'progress.json')
  done = 0
  if os.path.exists(path) and not a.no_resume:
    with open(path) as f:
      done = json.load(f)['done']

  def save():
    with open(path + '.tmp', 'w') as f:
      json.dump({'done': done}, f)
    os.replace(path + '.tmp', path)
    with open(os.path.join(a.workdir, 'checkpoints', 'state.bin'), 'wb') as f:
      f.write(b'\0' * 1024)

  try:
    while done < a.units:
      if a.time_limit_s is not None and time.time() - t0 + a.unit_s > a.time_limit_s:
        save()
        print(f'{a.name}: paused at unit {done} of {a.units}', flush=True)
        return 3
      time.sleep(a.unit_s)
      done += 1
      print(f'{a.name}: unit {done} of {a.units}', flush=True)
      if not a.no_resume:
        save()
  except KeyboardInterrupt:
    save()
    print(f'{a.name}: interrupted at unit {done}', flush=True)
    return 130
  save()
  with open(os.path.join(a.workdir, 'result.json'), 'w') as f:
    json.dump({'name': a.name, 'units': done}, f)
  with open(os.path.join(a.workdir, 'metrics.jsonl'), 'w') as f:
    f.write(json.dumps({'step': done}) + '\n')
  with open(os.path.join(a.workdir, 'plot.png'), 'wb') as f:
    f.write(b'\x89PNG fake')
  with open(os.path.join(a.workdir, 'big.npz'), 'wb') as f:
    f.write(b'\0' * 4096)
  with open(os.path.join(os.path.dirname(os.path.abspath(a.workdir)), 'order.txt'), 'a') as f:
    f.write(f'end {a.name}\n')
  print(f'{a.name}: done', flush=True)
  return 0


if __name__ == '__main__':
  sys.exit(main())
