"""A loop node's answers to the samples of the loop, one per sample.

Every loop node answers each input sample (its stamp) with its output messages, stamped
the same. Three rules hold for all of them (the controller, the state estimator, the
stepper driver), written once here:

- a sample older than the newest one taken is refused (``check``): its consumer would
  act on the past;
- a sample answered already is answered again with the same bytes, not computed again
  (``repeat``): a lock-step plant resends a sample whose answer did not come back, and
  a node that integrates (the controller's integral, the estimator's filter, the stepper's
  position) must not integrate it twice;
- an answer ends the node's part of the sample's chain (``answer`` calls the node's
  ``sample_done``: its loop monitor and the process's housekeeping).
"""

from __future__ import annotations

from collections.abc import Callable

from cip_ros.core.safety import check_stamp_order


class SampleReplies:
    """The stamps and the last answer of one loop node.

    Parameters
    ----------
    publish : callable
        Sends one answer's messages (serialised), in order.
    done : callable
        The node's ``sample_done(stamp_ns)``.
    """

    def __init__(self, publish: Callable[[tuple[bytes, ...]], None],
                 done: Callable[[int], None]) -> None:
        self._publish = publish
        self._done = done
        self.taken_ns = -1
        """Stamp of the newest sample taken (ns; -1 before the first)."""
        self.answered_ns = -1
        """Stamp of the newest sample answered (ns; -1 before the first)."""
        self._answer: tuple[bytes, ...] | None = None

    def check(self, stamp_ns: int) -> None:
        """Raise MessageError when the sample is older than the newest one taken."""
        check_stamp_order(stamp_ns, self.taken_ns)

    def repeat(self, stamp_ns: int, send: bool = True) -> bool:
        """Whether the sample was answered already (its answer sent again when ``send``).

        Otherwise the sample is taken: the caller computes and :meth:`answer` s it.
        """
        if stamp_ns == self.answered_ns:
            if send and self._answer is not None:
                self._publish(self._answer)
            return True
        self.taken_ns = stamp_ns
        return False

    def answer(self, stamp_ns: int, *messages: bytes) -> None:
        """Send the answer to the sample stamped ``stamp_ns`` and keep it for a resend."""
        self.answered_ns = stamp_ns
        self._answer = messages
        self._publish(messages)
        self._done(stamp_ns)

    def forget(self) -> None:
        """No answer to repeat (the node starts afresh: a controller armed again)."""
        self.answered_ns = -1
        self._answer = None
