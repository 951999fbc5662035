"""The layout: no command module under experiments/ imports another command module.

A command is a module that runs as a program (it has `if __name__ == '__main__':`); code two
commands share lives in a library module (act_jax/, envs_mjx/, or a helper under experiments/ that is
no command), so that the dependency graph shows the architecture and a command stays thin.
"""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXPERIMENTS = os.path.join(ROOT, 'experiments')


def _modules() -> dict[str, str]:
  """Dotted module name -> path, for every module under experiments/ except experiments/configs."""
  out = {}
  for folder, dirs, files in os.walk(EXPERIMENTS):
    dirs[:] = [d for d in dirs if d not in ('configs', '__pycache__')]
    for f in files:
      if f.endswith('.py'):
        rel = os.path.relpath(os.path.join(folder, f), ROOT)[: -len('.py')]
        name = rel.replace(os.sep, '.')
        out[name[: -len('.__init__')] if name.endswith('.__init__') else name] = os.path.join(folder, f)
  return out


def _is_command(tree: ast.Module) -> bool:
  for node in tree.body:
    if isinstance(node, ast.If) and isinstance(node.test, ast.Compare):
      names = [n.id for n in ast.walk(node.test) if isinstance(n, ast.Name)]
      consts = [n.value for n in ast.walk(node.test) if isinstance(n, ast.Constant)]
      if '__name__' in names and '__main__' in consts:
        return True
  return False


def _imported(tree: ast.Module, module: str) -> set[str]:
  """Every module name this module imports (also inside functions): `import a.b`, `from a import b`
  (a.b where b is a module), relative imports resolved."""
  package = module.rsplit('.', 1)[0]
  out = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      out.update(a.name for a in node.names)
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ''
      if node.level:
        parts = package.split('.')
        base = '.'.join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
      out.add(base)
      out.update(f'{base}.{a.name}' for a in node.names)
  return out


def test_no_command_imports_another_command():
  modules = _modules()
  trees = {name: ast.parse(open(path).read(), path) for name, path in modules.items()}
  commands = {name for name, tree in trees.items() if _is_command(tree)}
  assert {'experiments.collect', 'experiments.train', 'experiments.eval'} <= commands  # the check sees them
  bad = sorted(
    f'{name} imports {other}'
    for name, tree in trees.items()
    for other in _imported(tree, name) & commands
    if other != name
  )
  assert not bad, 'commands importing commands (move the shared code into a library module):\n' + '\n'.join(
    bad
  )


def test_the_libraries_never_import_the_commands_package():
  """act_jax/ and envs_mjx/ are libraries: nothing in them imports experiments (commands, configs,
  plans and their helpers sit above them)."""
  bad = []
  for package in ('act_jax', 'envs_mjx'):
    for folder, dirs, files in os.walk(os.path.join(ROOT, package)):
      dirs[:] = [d for d in dirs if d != '__pycache__']
      for f in files:
        if f.endswith('.py'):
          path = os.path.join(folder, f)
          name = os.path.relpath(path, ROOT)[: -len('.py')].replace(os.sep, '.')
          tree = ast.parse(open(path).read(), path)
          bad += [
            f'{name} imports {m}' for m in sorted(_imported(tree, name)) if m.split('.')[0] == 'experiments'
          ]
  assert not bad, 'library modules importing experiments:\n' + '\n'.join(bad)


def test_every_module_at_the_top_of_experiments_is_a_command():
  """experiments/*.py are the commands users run (`python -m experiments.NAME`); the code they share
  lives in experiments/lib/ (and the config files, plans, bench and analysis packages beside it)."""
  top = sorted(f[: -len('.py')] for f in os.listdir(EXPERIMENTS) if f.endswith('.py') and f != '__init__.py')
  assert {'collect', 'train', 'eval', 'export', 'queue'} <= set(top)
  helpers = [n for n in top if not _is_command(ast.parse(open(os.path.join(EXPERIMENTS, f'{n}.py')).read()))]
  assert not helpers, (
    f'modules at experiments/ that are no command (move them to experiments/lib/): {helpers}'
  )
