"""Running ``zedmap`` from a Processing algorithm.

The command line is echoed to the log, the CLI's JSON progress drives the
progress bar, its other output goes to the log, Cancel stops the whole process
tree, and a failure raises :class:`QgsProcessingException` with the CLI's
one-line error. The work itself is in :mod:`.process` (no QGIS there).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from qgis.core import QgsProcessingException, QgsProcessingFeedback

from . import process
from .settings import executable_setting


def executable() -> tuple[str, str]:
    """``(path, where it was found)``: provider setting > ``ZEDMAP_EXECUTABLE`` > ``PATH``."""
    try:
        return process.find_executable(executable_setting())
    except process.ExecutableNotFoundError as exc:
        raise QgsProcessingException(str(exc)) from None


def executable_or_none() -> str | None:
    try:
        return process.find_executable(executable_setting())[0]
    except process.ExecutableNotFoundError:
        return None


class _FeedbackBridge:
    """Turns the process's output into feedback calls (all in the algorithm's thread)."""

    def __init__(self, feedback: QgsProcessingFeedback | None) -> None:
        self.feedback = feedback
        self.stages: set[str] = set()
        self.best = 0.0

    def progress(self, event: dict[str, Any]) -> None:
        fb = self.feedback
        if fb is None:
            return
        stage = event.get("stage")
        if stage and stage not in self.stages:
            self.stages.add(stage)
            fb.pushInfo(f"zedmap: stage {stage}")
        elif event.get("progress") is None and event.get("message") and not stage:
            fb.pushInfo(f"zedmap: {event['message']}")
        text = process.progress_text(event)
        if text:
            fb.setProgressText(text)
        if event.get("progress") is not None:
            # the CLI reports the overall percentage; a sub-task that starts at 0 does not move the bar back
            self.best = max(self.best, float(event["progress"]))
            fb.setProgress(self.best)

    def stderr(self, line: str) -> None:
        fb = self.feedback
        if fb is None or not line.strip():
            return
        if process.is_error_line(line):
            return  # the exception raised on the non-zero exit carries it
        if process.is_warning_line(line) and hasattr(fb, "pushWarning"):
            fb.pushWarning(line)
        else:
            fb.pushInfo(line)

    def stdout(self, line: str, echo: bool) -> None:
        if self.feedback is not None and echo and line.strip():
            self.feedback.pushConsoleInfo(line)


def executable_for(feedback: QgsProcessingFeedback | None) -> str:
    """The executable, with where it was found in the log."""
    exe, where = executable()
    if feedback is not None:
        feedback.pushDebugInfo(f"zedmap executable from the {where}: {exe}")
    return exe


def run(
    cmd: Sequence[str],
    feedback: QgsProcessingFeedback | None,
    echo_stdout: bool = True,
    finish_on_cancel: float = 0.0,
) -> process.ProcessResult:
    """Run the command line ``cmd`` (``[zedmap, ...]``); the result when it exits with 0, else
    QgsProcessingException with the CLI's one-line error.

    On cancel the process group gets SIGTERM, then SIGKILL after a few seconds.
    With ``finish_on_cancel`` > 0 (seconds; ``zedmap watch``, which writes its
    products on SIGTERM) it is given that long to finish, and a run that then
    exits with 0 counts as done (``result.canceled`` says it was stopped)."""
    cmd = [str(a) for a in cmd]
    exe = cmd[0]
    bridge = _FeedbackBridge(feedback)
    if feedback is not None:
        feedback.pushCommandInfo(process.format_command(cmd))
    try:
        result = process.run_process(
            cmd,
            on_progress=bridge.progress,
            on_stderr=bridge.stderr,
            on_stdout=lambda line: bridge.stdout(line, echo_stdout),
            is_canceled=(feedback.isCanceled if feedback is not None else None),
            grace=finish_on_cancel if finish_on_cancel > 0 else 5.0,
        )
    except OSError as exc:
        raise QgsProcessingException(f"cannot start {exe}: {exc}") from None
    if result.canceled and finish_on_cancel > 0 and result.returncode == 0:
        if feedback is not None:
            feedback.pushInfo(f"zedmap stopped on request and wrote its products ({result.seconds:.1f} s)")
        return result
    if result.canceled:
        if feedback is not None:
            feedback.pushInfo(f"zedmap was canceled (process group {result.pid} stopped)")
        raise QgsProcessingException("zedmap was canceled")
    if result.returncode != 0:
        raise QgsProcessingException(result.failure_message())
    if result.error and feedback is not None:
        feedback.reportError(result.error, False)
    if feedback is not None:
        feedback.setProgress(100.0)
        feedback.pushInfo(f"zedmap finished in {result.seconds:.1f} s")
    return result


def stdout_json(result: process.ProcessResult) -> Any:
    """The JSON a command printed on stdout (``--json``)."""
    text = "\n".join(result.stdout).strip()
    start = text.find("{")
    if start < 0:
        raise QgsProcessingException("zedmap printed no JSON result")
    try:
        return json.loads(text[start:])
    except ValueError as exc:
        raise QgsProcessingException(f"cannot read zedmap's JSON result ({exc})") from None
