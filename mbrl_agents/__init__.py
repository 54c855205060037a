"""mbrl_agents: model-based reinforcement learning with learned forward models and optimal control.

Importing the package registers the ``mbrl/`` Gymnasium envs (see :mod:`envs`), yet loads neither
Gymnasium nor SB3 itself: ``import mbrl_agents.control`` stays a torch-only import. If Gymnasium is
already imported, the envs are registered at once; otherwise right after Gymnasium's own import
finishes, whenever and by whom it happens (a one-shot import hook, :class:`_RegisterAfterGymnasium`).
The agents (``mbrl_agents.ILQR`` ...) are imported on first access.
"""

from __future__ import annotations

import importlib
import sys
from typing import TYPE_CHECKING, Any, cast

if TYPE_CHECKING:
    from importlib.abc import Loader
    from importlib.machinery import ModuleSpec
    from types import ModuleType

    from mbrl_agents.agents import ILQR, LQR, MBPO, PETS, PILCO

__version__ = "0.1.0"

__all__ = ["ILQR", "LQR", "MBPO", "PETS", "PILCO", "__version__"]

#: Lazily imported attributes: name -> module that defines it.
_LAZY: dict[str, str] = {"ILQR": "mbrl_agents.agents", "LQR": "mbrl_agents.agents",
                         "MBPO": "mbrl_agents.agents", "PETS": "mbrl_agents.agents",
                         "PILCO": "mbrl_agents.agents"}


def __getattr__(name: str) -> Any:
    """The agents, imported on first access (PEP 562): they load SB3, Gymnasium and TensorBoard."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


def _register_envs() -> None:
    """Registers the ``mbrl/`` env ids (importing :mod:`envs` does, by string entry points)."""
    import envs  # noqa: F401


class _RegisterAfterGymnasium:
    """A one-shot ``sys.meta_path`` finder: when ``gymnasium`` is imported, it wraps the loader
    that would load it so that :func:`_register_envs` runs right after Gymnasium's module has
    executed, then removes itself. Gymnasium has no plugin entry points, and importing it here
    would cost every torch-only user about 0.25 s more."""

    def find_spec(self, fullname: str, path: Any = None,
                  target: ModuleType | None = None) -> ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        for finder in sys.meta_path:  # the finder that would have found it without us
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = cast("Loader", _PostExecLoader(spec.loader, self))
                return spec
        return None


class _PostExecLoader:
    """Gymnasium's own loader, plus :func:`_register_envs` after its ``exec_module``."""

    def __init__(self, loader: Any, hook: _RegisterAfterGymnasium) -> None:
        self._loader, self._hook = loader, hook

    def __getattr__(self, name: str) -> Any:  # everything else is the real loader's
        return getattr(self._loader, name)

    def create_module(self, spec: ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)  # type: ignore[no-any-return]

    def exec_module(self, module: ModuleType) -> None:
        # Gymnasium sees its real loader (importlib.resources and friends look at it).
        module.__loader__ = self._loader
        if module.__spec__ is not None:
            module.__spec__.loader = self._loader
        self._loader.exec_module(module)
        # Gymnasium imported fine: the hook has done its job (a failed import leaves it in place).
        if self._hook in sys.meta_path:
            sys.meta_path.remove(self._hook)
        _register_envs()


if "gymnasium" in sys.modules:
    _register_envs()
elif not any(type(f).__name__ == _RegisterAfterGymnasium.__name__ for f in sys.meta_path):  # reload-safe
    sys.meta_path.insert(0, _RegisterAfterGymnasium())
