"""
Disturbances of the simulated endoscope, seeded and reproducible (paper Corollary 1, Discussion).

What the model-free controller never sees but a real tendon-driven endoscope has:

- a bounded external joint torque d(t) (constant, sinusoid or band-limited random), the ``d`` of
  ``M q'' + C q' + g = tau + d``;
- bounded noise on the measured joint positions and velocities;
- tendon hysteresis between the commanded and the transmitted effort (Bouc-Wen);
- a transport delay of the command.

A disturbance is written as a SPEC string of ``;``-separated parts (any subset, any order)::

    torque=const:D1,D2,D3            constant torque per joint [N, N m, N m]
    torque=sine:D1,D2,D3@F           D_i sin(2 pi F t + phase_i), F in Hz, random phases
    torque=random:D1,D2,D3@B         band-limited random with bandwidth B (Hz), |d_i| <= D_i
    noise=P,V                        uniform measurement noise, |dq| <= P (m|rad), |dq'| <= V
    hysteresis=K                     Bouc-Wen, K in (0, 1]: share of the effort that is hysteretic
    delay=S                          command transport delay in seconds (whole plant ticks)
    seed=N                           random seed (default 0)

e.g. ``torque=sine:2e-3,2e-6,5e-7@2;noise=1e-6,1e-5;seed=3``. Every part is bounded, so the
``||d||_inf`` of the paper's ISSf bound is known: :attr:`DisturbanceSpec.torque_bound`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
import enum
import math

import numpy as np

from esd_ros.contract.errors import EsdError

JOINT_COUNT = 3
# Bouc-Wen shape (Ismail et al. 2009 notation): z' = A u' - beta |u'| |z|^(n-1) z - gamma u' |z|^n.
# With A = 1 and beta + gamma = 1 / u_ref the loop saturates at |z| ~ u_ref: a hysteresis loop
# as wide as the effort itself, the worst case of a slack tendon (the classical dissipative loop;
# beta = gamma, n = 1).
BOUC_WEN_A = 1.0
BOUC_WEN_BETA_SHARE = 0.5
BOUC_WEN_EXPONENT = 1.0
# Efforts below this (N or N m) set the Bouc-Wen reference scale, so zero commands stay finite.
_BOUC_WEN_MIN_SCALE = 1e-12


NOMINAL_SPEC = 'none'


class TorqueKind(enum.Enum):
    NONE = 'none'
    CONSTANT = 'const'
    SINE = 'sine'
    RANDOM = 'random'


class DisturbanceSpecError(EsdError, ValueError):
    """A SPEC string that cannot be used: names the part and what is wrong."""


@dataclass(frozen=True)
class DisturbanceSpec:
    torque_kind: TorqueKind = TorqueKind.NONE
    torque_bound: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N, N m, N m per joint
    torque_frequency: float = 0.0       # Hz: sine frequency or random bandwidth
    position_noise: float = 0.0         # m | rad, uniform bound on measured joint positions
    velocity_noise: float = 0.0         # m/s | rad/s, uniform bound on measured velocities
    hysteresis: float = 0.0             # share of the effort through the Bouc-Wen element
    delay: float = 0.0                  # s, command transport delay
    seed: int = 0

    @property
    def is_zero(self) -> bool:
        """:return: whether this disturbs nothing (the nominal plant)."""
        return (
            self.torque_kind is TorqueKind.NONE
            and self.position_noise == 0.0
            and self.velocity_noise == 0.0
            and self.hysteresis == 0.0
            and self.delay == 0.0
        )

    def to_spec(self) -> str:
        """:return: the SPEC string that parses back to this (canonical form; 'none')."""
        if self.is_zero:
            return NOMINAL_SPEC
        parts = []
        if self.torque_kind is not TorqueKind.NONE:
            bounds = ','.join(repr(value) for value in self.torque_bound)
            frequency = '' if self.torque_kind is TorqueKind.CONSTANT else (
                f'@{self.torque_frequency!r}')
            parts.append(f'torque={self.torque_kind.value}:{bounds}{frequency}')
        if self.position_noise or self.velocity_noise:
            parts.append(f'noise={self.position_noise!r},{self.velocity_noise!r}')
        if self.hysteresis:
            parts.append(f'hysteresis={self.hysteresis!r}')
        if self.delay:
            parts.append(f'delay={self.delay!r}')
        parts.append(f'seed={self.seed}')
        return ';'.join(parts)


def _number(text: str, part: str) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise DisturbanceSpecError(f'{part!r}: {text!r} is not a number') from err
    if not math.isfinite(value) or value < 0.0:
        raise DisturbanceSpecError(f'{part!r}: {text!r} must be finite and >= 0')
    return value


def parse_disturbance(spec: str) -> DisturbanceSpec:
    """
    Parse a disturbance SPEC (module docstring).

    :param spec: the SPEC string; empty or 'none' is the nominal plant.
    :return: the validated spec.
    :raises DisturbanceSpecError: naming the part that is wrong.
    """
    given: set[str] = set()
    kind, frequency = TorqueKind.NONE, 0.0
    bounds: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_noise, velocity_noise = 0.0, 0.0
    hysteresis, delay, seed = 0.0, 0.0, 0
    text = spec.strip()
    if text in ('', NOMINAL_SPEC):
        return DisturbanceSpec()
    for part in (piece.strip() for piece in text.split(';')):
        if not part:
            continue
        key, separator, value = part.partition('=')
        if not separator:
            raise DisturbanceSpecError(f'{part!r}: expected key=value')
        key = key.strip()
        if key in given:
            raise DisturbanceSpecError(f'{part!r}: {key!r} given twice')
        given.add(key)
        if key == 'torque':
            kind_text, colon, rest = value.partition(':')
            try:
                kind = TorqueKind(kind_text)
            except ValueError as err:
                raise DisturbanceSpecError(
                    f'{part!r}: torque kind must be const, sine or random, got {kind_text!r}'
                ) from err
            if not colon or kind is TorqueKind.NONE:
                raise DisturbanceSpecError(f'{part!r}: expected torque=KIND:D1,D2,D3[@F]')
            bounds_text, at, frequency_text = rest.partition('@')
            given_bounds = [_number(item, part) for item in bounds_text.split(',')]
            if len(given_bounds) != JOINT_COUNT:
                raise DisturbanceSpecError(f'{part!r}: give {JOINT_COUNT} bounds (one per joint)')
            bounds = (given_bounds[0], given_bounds[1], given_bounds[2])
            if kind is TorqueKind.CONSTANT:
                if at:
                    raise DisturbanceSpecError(f'{part!r}: a constant torque has no frequency')
                frequency = 0.0
            else:
                if not at:
                    raise DisturbanceSpecError(f'{part!r}: {kind.value} needs @FREQUENCY_HZ')
                frequency = _number(frequency_text, part)
                if frequency <= 0.0:
                    raise DisturbanceSpecError(f'{part!r}: the frequency must be > 0 Hz')
        elif key == 'noise':
            values = [_number(item, part) for item in value.split(',')]
            if len(values) != 2:
                raise DisturbanceSpecError(f'{part!r}: expected noise=POSITION,VELOCITY')
            position_noise, velocity_noise = values
        elif key == 'hysteresis':
            share = _number(value, part)
            if share > 1.0:
                raise DisturbanceSpecError(f'{part!r}: the hysteretic share must be <= 1')
            hysteresis = share
        elif key == 'delay':
            delay = _number(value, part)
        elif key == 'seed':
            try:
                seed = int(value)
            except ValueError as err:
                raise DisturbanceSpecError(f'{part!r}: the seed must be an integer') from err
        else:
            raise DisturbanceSpecError(
                f'{part!r}: unknown part {key!r} (torque, noise, hysteresis, delay, seed)'
            )
    return DisturbanceSpec(
        torque_kind=kind,
        torque_bound=bounds,
        torque_frequency=frequency,
        position_noise=position_noise,
        velocity_noise=velocity_noise,
        hysteresis=hysteresis,
        delay=delay,
        seed=seed,
    )


class BoucWenTransmission:
    """Per-joint Bouc-Wen hysteresis between commanded and transmitted effort."""

    def __init__(self, share: float) -> None:
        """
        Create the transmission.

        :param share: in [0, 1]; 0 is a rigid tendon (effort passes unchanged).
        """
        self._share = share
        self._z = np.zeros(JOINT_COUNT)
        self._previous = np.zeros(JOINT_COUNT)
        self._scale = np.full(JOINT_COUNT, _BOUC_WEN_MIN_SCALE)

    def transmit(self, command: np.ndarray) -> np.ndarray:
        """
        Advance the hysteresis state by one command sample.

        :param command: commanded effort this tick.
        :return: the effort that reaches the joints: (1 - K) u + K z.
        """
        if self._share == 0.0:
            return command
        increment = command - self._previous
        self._previous = command.copy()
        self._scale = np.maximum(self._scale, np.abs(command))
        beta = BOUC_WEN_BETA_SHARE / self._scale
        gamma = (1.0 - BOUC_WEN_BETA_SHARE) / self._scale
        magnitude = np.abs(self._z) ** BOUC_WEN_EXPONENT
        # One explicit Euler step in the command increment: rate-independent by construction.
        self._z = self._z + (
            BOUC_WEN_A * increment
            - beta * np.abs(increment) * magnitude * np.sign(self._z)
            - gamma * increment * magnitude
        )
        return (1.0 - self._share) * command + self._share * self._z


class Disturbance:
    """The live disturbance of one run: deterministic for a given spec, rate and seed."""

    def __init__(self, spec: DisturbanceSpec, period_s: float) -> None:
        """
        Create the disturbance of a run.

        :param spec: what to disturb.
        :param period_s: plant period (s): delay and random bandwidth are in ticks of it.
        """
        self.spec = spec
        self._period_s = period_s
        self._rng = np.random.default_rng(spec.seed)
        self._bounds = np.asarray(spec.torque_bound, dtype=float)
        self._phases = self._rng.uniform(0.0, 2.0 * math.pi, JOINT_COUNT)
        self._random_state = np.zeros(JOINT_COUNT)
        if spec.torque_kind is TorqueKind.RANDOM:
            # First-order low-pass of white noise, clipped to the bound: band-limited, bounded.
            self._smoothing = 1.0 - math.exp(-2.0 * math.pi * spec.torque_frequency * period_s)
        self._transmission = BoucWenTransmission(spec.hysteresis)
        self._delay_ticks = round(spec.delay / period_s)
        self._pending: deque[np.ndarray] = deque(
            [np.zeros(JOINT_COUNT)] * self._delay_ticks
        )

    @property
    def delay_ticks(self) -> int:
        """:return: the command transport delay in plant ticks."""
        return self._delay_ticks

    def external_torque(self, time_s: float) -> np.ndarray:
        """
        Compute d(t), the external joint torque at a time.

        :param time_s: plant time (s); call once per tick, in order (random kinds keep state).
        :return: d [N, N m, N m], |d_i| <= bound_i.
        """
        kind = self.spec.torque_kind
        if kind is TorqueKind.NONE:
            return np.zeros(JOINT_COUNT)
        if kind is TorqueKind.CONSTANT:
            return self._bounds.copy()
        if kind is TorqueKind.SINE:
            return self._bounds * np.sin(
                2.0 * math.pi * self.spec.torque_frequency * time_s + self._phases
            )
        white = self._rng.uniform(-1.0, 1.0, JOINT_COUNT)
        self._random_state += self._smoothing * (white * math.sqrt(3.0) - self._random_state)
        return np.clip(self._random_state, -1.0, 1.0) * self._bounds

    def applied_effort(self, command: np.ndarray, time_s: float) -> np.ndarray:
        """
        Turn this tick's command into the effort the joints feel.

        :param command: the commanded effort.
        :param time_s: plant time (s).
        :return: delayed, hysteretic command plus d(t).
        """
        if self._delay_ticks:
            self._pending.append(np.array(command, dtype=float))
            command = self._pending.popleft()
        return self._transmission.transmit(np.asarray(command, dtype=float)) + (
            self.external_torque(time_s)
        )

    def measure(self, positions: np.ndarray, velocities: np.ndarray) -> tuple[
            np.ndarray, np.ndarray]:
        """
        Add the measurement noise to a joint state.

        :param positions: true joint positions.
        :param velocities: true joint velocities.
        :return: (measured positions, measured velocities).
        """
        spec = self.spec
        if spec.position_noise:
            positions = positions + self._rng.uniform(
                -spec.position_noise, spec.position_noise, JOINT_COUNT)
        if spec.velocity_noise:
            velocities = velocities + self._rng.uniform(
                -spec.velocity_noise, spec.velocity_noise, JOINT_COUNT)
        return positions, velocities


def disturbance_bound(spec: DisturbanceSpec) -> float:
    """
    Return ``||d||_inf`` of the external torque, the paper's ISSf disturbance level.

    :param spec: the disturbance.
    :return: the largest per-joint bound (mixed units: N for d1, N m for the bending joints).
    """
    return float(max(spec.torque_bound)) if spec.torque_kind is not TorqueKind.NONE else 0.0


__all__: Sequence[str] = (
    'BoucWenTransmission',
    'Disturbance',
    'DisturbanceSpec',
    'DisturbanceSpecError',
    'TorqueKind',
    'disturbance_bound',
    'parse_disturbance',
)
