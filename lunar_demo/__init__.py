"""lunar-demo: a teaching and what-if lab for learning-based lunar rover path planning.

The project's folders install under this one import root (setuptools ``package-dir``),
so they cannot clash with other distributions' top-level ``app`` or ``agents``:

    app/        → lunar_demo.app        (CLI, browser lab)
    agents/     → lunar_demo.agents     (PPO/DQN, A*, baselines, evaluation, sweeps)
    curricula/  → lunar_demo.curricula  (stage files, make_env)
    assets/     → lunar_demo.assets     (shipped agents, rover URDF)
    lunar_env/  → lunar_env             (the Gymnasium env; imports nothing above it)
"""

import os as _os

# In an installed copy the subpackages sit inside this folder. In a source checkout
# (tests run from the repository, an editable install) they are the folders beside it.
_here = _os.path.dirname(_os.path.abspath(__file__))
_src = _os.path.dirname(_here)
if not _os.path.isdir(_os.path.join(_here, "app")) and _os.path.isfile(_os.path.join(_src, "app", "__init__.py")):
    __path__.append(_src)  # type: ignore[name-defined]  # noqa: F821
