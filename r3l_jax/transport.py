"""The actor/learner link: numbered transitions one way, policy parameters the other, over ZeroMQ.

Why ZeroMQ (`pyzmq`): there is no broker to install or keep alive on a robot host, only a library
in each process; its two patterns are the two flows of a SERL-style split: PUSH/PULL carries the
transitions (delivered in order, held back while no learner is connected) and PUB/SUB the
parameters (each subscriber keeps only the newest message, so an actor acts on the latest policy
and never on a queue of stale ones); and the same code runs over `tcp://` between two hosts or
`ipc://` on one. The learner binds both endpoints and the actor connects, so either may start,
die and start again first: ZeroMQ reconnects by itself.

Delivery is not acknowledged by ZeroMQ, and the messages queued to a learner that dies are lost
with it. So transitions carry sequence numbers, the learner accepts only the next one it lacks,
and the actor keeps a bounded `Outbox` that it re-sends from when the learner says it is missing
some (`LearnerStatus`). Asked for transitions older than any it still holds (an actor started after
them, or an outbox that overflowed), the outbox says which are gone (`Lost`, ahead of what it
re-sends), so that a learner waiting for them hears it rather than waiting for good. Messages are
msgpack (`flax.serialization`) of nested dicts of arrays.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import zmq
from flax import serialization

# Transitions a connected learner's pipe holds before a send waits in the outbox instead.
SEND_HIGH_WATER = 1000


class TransportError(RuntimeError):
    """An endpoint that cannot be bound or connected; the message names it."""


def encode(message: dict) -> bytes:
    return serialization.msgpack_serialize(message)


def decode(data: bytes) -> dict:
    return serialization.msgpack_restore(data)


def transition_message(seq: int, obs: dict, action: np.ndarray, next_obs: dict) -> bytes:
    """One step: its sequence number, the observation acted on, the action, the observation after it."""
    return encode({"seq": int(seq), "obs": obs, "action": np.asarray(action, np.float32), "next_obs": next_obs})


@dataclasses.dataclass(frozen=True)
class Lost:
    """What the actor says, on the transitions' channel, when asked to re-send from `first` and its
    oldest transition is `last` + 1: transitions `first`..`last` exist nowhere any more."""

    first: int
    last: int

    @property
    def count(self) -> int:
        return self.last - self.first + 1


def lost_message(lost: Lost) -> bytes:
    """A `Lost` as it travels: keyed "lost", where a transition's message has "seq"."""
    return encode({"lost": dataclasses.asdict(lost)})


@dataclasses.dataclass(frozen=True)
class LearnerStatus:
    """What the learner says with every parameter message. `held`: the last sequence number it holds
    (-1: none); `saved`: the last one in its newest checkpoint, which a restarted learner goes back
    to, so the actor may forget the transitions up to it; `incarnation`: one per learner process
    start; `resends`: how many times this learner found a gap. A new incarnation or a new resend
    request makes the actor re-send from `held + 1`, or say which of those are `Lost`."""

    held: int
    saved: int
    incarnation: str
    resends: int


class Outbox:
    """The actor's transitions the learner may still lack, oldest first, at most `size` of them.

    Entries up to the learner's last checkpoint are forgotten; past `size` the oldest are dropped
    (and counted in `dropped`): a learner away that long loses them, and is told so (`rewind`).
    """

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"outbox size must be >= 1, got {size}")
        self.messages: collections.deque[tuple[int, bytes]] = collections.deque()
        self.size, self.next_to_send, self.dropped = size, 0, 0
        # The number after the last entry added: the oldest an emptied outbox can still send.
        self.end = 0
        self.lost: Lost | None = None  # to be said ahead of the next entry sent

    def add(self, seq: int, message: bytes) -> None:
        if self.messages and seq != self.messages[-1][0] + 1:
            raise ValueError(f"outbox: transition {seq} does not follow {self.messages[-1][0]}")
        if not self.messages:
            self.next_to_send = max(self.next_to_send, seq)
        self.messages.append((seq, message))
        self.end = seq + 1
        if len(self.messages) > self.size:
            self.messages.popleft()
            self.dropped += 1

    def forget_through(self, seq: int) -> None:
        while self.messages and self.messages[0][0] <= seq:
            self.messages.popleft()

    def rewind(self, seq: int) -> Lost | None:
        """Send again from `seq` on. What of that it no longer holds (dropped, or never added: an
        outbox started later) is returned as `Lost`, which the next `flush` says first; the entries
        go on from the oldest kept."""
        oldest = self.messages[0][0] if self.messages else self.end
        self.next_to_send = seq
        # A later rewind replaces an unsaid loss: it answers a newer request.
        self.lost = Lost(seq, oldest - 1) if seq < oldest else None
        return self.lost

    def flush(self, send) -> int:
        """`send(bytes) -> bool` a pending `Lost`, then every unsent entry in order, until one is
        refused; how many entries went."""
        if self.lost is not None:
            if not send(lost_message(self.lost)):
                return 0
            self.lost = None
        sent = 0
        first = self.messages[0][0] if self.messages else self.next_to_send
        self.next_to_send = max(self.next_to_send, first)
        while self.messages and self.next_to_send <= self.messages[-1][0]:
            if not send(self.messages[self.next_to_send - first][1]):
                break
            self.next_to_send += 1
            sent += 1
        return sent


def _socket(context: zmq.Context, kind: int, endpoint: str, bind: bool) -> zmq.Socket:
    socket = context.socket(kind)
    socket.setsockopt(zmq.LINGER, 0)  # closing never waits for a peer that is gone
    try:
        socket.bind(endpoint) if bind else socket.connect(endpoint)
    except zmq.ZMQError as error:
        socket.close()
        raise TransportError(f"cannot {'bind' if bind else 'connect'} {endpoint}: {error}") from None
    return socket


class LearnerLink:
    """The learner's end: binds `transitions` (PULL) and `params` (PUB)."""

    def __init__(self, transitions: str, params: str):
        self.context = zmq.Context()
        self.pull = _socket(self.context, zmq.PULL, transitions, bind=True)
        try:
            self.pub = _socket(self.context, zmq.PUB, params, bind=True)
        except TransportError:
            self.close()
            raise

    def receive(self, timeout_ms: int, limit: int) -> list[dict]:
        """The transitions that arrive within `timeout_ms` (all that are queued, up to `limit`)."""
        if not self.pull.poll(timeout_ms):
            return []
        messages = []
        while len(messages) < limit:
            try:
                messages.append(decode(self.pull.recv(zmq.NOBLOCK)))
            except zmq.Again:
                break
        return messages

    def publish(self, status: LearnerStatus, parameters: dict) -> None:
        self.pub.send(encode({"status": dataclasses.asdict(status), "parameters": parameters}))

    def close(self) -> None:
        self.context.destroy(linger=0)


class ActorLink:
    """The actor's end: connects `transitions` (PUSH) and `params` (SUB, the newest message only)."""

    def __init__(self, transitions: str, params: str):
        self.context = zmq.Context()
        self.push = self.context.socket(zmq.PUSH)
        # Queue only toward a learner that is connected: what a pipe to a dead one held is lost.
        self.push.setsockopt(zmq.IMMEDIATE, 1)
        self.push.setsockopt(zmq.SNDHWM, SEND_HIGH_WATER)
        self.sub = self.context.socket(zmq.SUB)
        self.sub.setsockopt(zmq.CONFLATE, 1)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        for socket, endpoint in ((self.push, transitions), (self.sub, params)):
            socket.setsockopt(zmq.LINGER, 0)
            try:
                socket.connect(endpoint)
            except zmq.ZMQError as error:
                self.close()
                raise TransportError(f"cannot connect {endpoint}: {error}") from None

    def send(self, message: bytes) -> bool:
        try:
            self.push.send(message, zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False

    def latest(self) -> tuple[LearnerStatus, dict] | None:
        """The newest parameter message since the last call, or None."""
        try:
            message = decode(self.sub.recv(zmq.NOBLOCK))
        except zmq.Again:
            return None
        return LearnerStatus(**message["status"]), message["parameters"]

    def close(self) -> None:
        self.context.destroy(linger=0)
