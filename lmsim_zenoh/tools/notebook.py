"""Click-to-goal in a Jupyter notebook or a Voilà page: Rerun's notebook viewer, and a goal per click.

    from lmsim_zenoh.tools.notebook import ClickToGoal
    ctg = ClickToGoal(connect="tcp/127.0.0.1:7447")          # the demo's router
    ctg.viewer("rerun+http://127.0.0.1:9876/proxy")          # the viewer node's server; click on the map

Rerun's native viewer reports no clicks to Python; its notebook viewer does (``Viewer.on_event``).
The notebook viewer shows what the ``lmsim viewer`` node serves (``--serve``, as ``lmsim demo`` does
without a display) and hands each selection to :class:`nodes.click_goal.ClickGoalLogic`, which runs
on the bus in a thread of this process and publishes ``plan/goal``. See docs/click_to_goal.ipynb.

Needs the ``notebook`` extra: ``pip install 'lmsim-zenoh[notebook]'`` (rerun-notebook, Voilà).
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import replace
from typing import Any

from lmsim_zenoh.core.options import UsageError
from lmsim_zenoh.runtime.adapter import run_node
from lmsim_zenoh.runtime.bus import DEFAULT_CONNECT_TIMEOUT, BusConfig
from lmsim_zenoh.runtime.registry import node_module
from lmsim_zenoh.tools.goal_click import Click

log = logging.getLogger("lmsim.click-goal")
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"  # `lmsim viewer --serve` with its default port


class ClickToGoal:
    """Runs the click-goal node on the bus in a background thread; :meth:`on_event` is the viewer callback."""

    def __init__(self, connect: str = "tcp/127.0.0.1:7447", *, namespace: str = "", zenoh_config: str | None = None,
                 timeout: float = 5.0, node_name: str = "click-goal",
                 connect_timeout: float = DEFAULT_CONNECT_TIMEOUT) -> None:
        click_goal = node_module("click_goal")
        opts = click_goal.ClickGoalOptions(timeout=timeout)
        opts.check()
        self.logic = click_goal.ClickGoalLogic(opts)
        self.error: BaseException | None = None
        self.exit_code: int | None = None
        bc = BusConfig(connect=(connect,), namespace=namespace, zenoh_config=zenoh_config, node_name=node_name,
                       connect_timeout=connect_timeout)
        nd = replace(click_goal.NODE, make=lambda o: self.logic)
        self._thread = threading.Thread(target=self._run, args=(nd, opts, bc), name="lmsim-click-goal", daemon=True)
        self._thread.start()
        # Say now, in the cell that made it, when the bus cannot be reached.
        if not self.logic.started.wait(connect_timeout + 5.0) and self.error is None:
            self.error = UsageError(f"the click-goal node did not start within {connect_timeout + 5.0:.0f} s")
        if self.error is not None:
            raise self.error

    def _run(self, nd, opts, bc) -> None:
        try:
            self.exit_code = run_node(nd, opts, bc)
        except BaseException as e:  # SessionError (no router), UsageError: re-raised in __init__ or shown by status()
            self.error = e
            self.logic.started.set()

    def on_event(self, event: Any) -> None:
        """Give this to ``rerun.notebook.Viewer.on_event``."""
        self.logic.on_event(event)

    def viewer(self, url: str = DEFAULT_VIEWER_URL, *, width: int | str = "auto", height: int | str = 640,
               **kwargs: Any) -> Any:
        """A ``rerun.notebook.Viewer`` on ``url`` whose clicks go to this object (show it as a cell's value)."""
        # The widget's script and wasm from this machine (the default fetches them from the web); must be
        # set before rerun_notebook is first imported.
        os.environ.setdefault("RERUN_NOTEBOOK_ASSET", "serve-local")
        import rerun.notebook as rrn

        v = rrn.Viewer(url=url, width=width, height=height, **kwargs)
        v.on_event(self.on_event)
        return v

    def status_label(self) -> Any:
        """An ipywidgets Label showing :meth:`status`, kept up to date as clicks and viewer times arrive."""
        import ipywidgets

        label = ipywidgets.Label(value=self.status())
        self.logic.listeners.append(lambda: setattr(label, "value", self.status()))
        return label

    @property
    def clicks(self) -> list[Click]:
        return list(self.logic.clicks)

    def status(self) -> str:
        if self.error is not None:
            return f"stopped: {type(self.error).__name__}: {self.error}"
        last = self.logic.clicks[-1] if self.logic.clicks else None
        tail = "" if last is None else (f"; last goal ({last.goal[0]:.2f}, {last.goal[1]:.2f})" if last.goal else
                                        f"; last click ignored: {last.reason}")
        answer = self.logic.answers[-1] if self.logic.answers else None
        if answer is not None and not answer.accepted:  # e.g. a click on a wall: the planner says why
            tail += f"; the planner rejected goal ({answer.x:.2f}, {answer.y:.2f}): {answer.reason}"
        return self.logic.status() + tail

    def close(self, timeout: float = 5.0) -> None:
        """Stop the node (its bus session closes) and wait for its thread."""
        self.logic.stop()
        self._thread.join(timeout)

    def __enter__(self) -> ClickToGoal:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
