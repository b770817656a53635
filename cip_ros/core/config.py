"""The one typed configuration of cip_ros: every parameter any node or tool reads.

Frozen dataclasses describe everything; each field is declared with :func:`param`, which
records its units, a description, its valid range and which nodes declare it. The same
records drive the validation here, the typed ROS parameter descriptors of the nodes and
the generated parameter reference (docs/parameters.md), so a limit is written once.

The YAML layout is a ROS 2 parameters file (``/**: ros__parameters:``), so one file
(config/cip_ros.yaml) holds every parameter and serves ``--params-file`` and the offline
tools alike; each node declares only the parameters it reads. Controller fields and a
few run-wide settings sit at the top level (``alpha``, ``mode``, ``scenario``...), so
``-p alpha:=0.7`` works; the other sections are nested (``model.half_length_m``).
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Any, NamedTuple

import yaml

from cip_ros.core.errors import ConfigError

NODES = ('plant_sim', 'encoder_driver', 'state_estimator', 'controller', 'stepper_driver',
         'recorder', 'rig_bridge')
"""The nodes of the graph, by the names they run under."""
LOOP = ('encoder_driver', 'state_estimator', 'controller', 'stepper_driver')
DEVICES = ('plant_sim', 'rig_bridge')
"""The two stand-ins for the rig's hardware: the simulation and the serial bridge."""


def param(default: Any, units: str, description: str, *, low: float | None = None,
          high: float | None = None, low_open: bool = False, high_open: bool = False,
          choices: tuple[str, ...] | None = None, length: int | None = None,
          nodes: tuple[str, ...] | None = None, fixed: bool | tuple[str, ...] = False) -> Any:
    """Declare a configuration field: default, units, description, range and users.

    ``nodes``: the nodes that declare it (default: the nodes of its section).
    ``fixed``: read-only at runtime, in every node (True) or in the nodes named.
    """
    meta = {'units': units, 'description': description, 'low': low, 'high': high,
            'low_open': low_open, 'high_open': high_open, 'choices': choices,
            'length': length, 'nodes': nodes, 'fixed': fixed}
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class PhysicalParameters:
    """Physical parameters of the cart and pendulum (paper, Section IV).

    The paper gives g, m_c, m_p and L. It leaves out I and k_d: the defaults treat the
    pendulum as a uniform rod (I = m_p L^2 / 3 about its centre of mass) with a
    ball-bearing pivot whose damping gives a damping ratio of about 0.4 % on the hanging
    pendulum. m_c does not enter the acceleration-input model (the stepper imposes the
    cart's motion); it is kept for completeness.
    """

    gravity_m_s2: float = param(9.81, 'm/s^2', 'Acceleration of gravity g', low=0.0,
                                high=100.0, low_open=True)
    cart_mass_kg: float = param(0.8, 'kg', 'Cart mass m_c (not used by the acceleration-input '
                                'model)', low=0.0, high=1000.0, low_open=True)
    pendulum_mass_kg: float = param(0.188, 'kg', 'Pendulum mass m_p', low=0.0, high=100.0,
                                    low_open=True)
    half_length_m: float = param(0.34, 'm', 'Pivot to centre of mass L (half-length)',
                                 low=0.0, high=10.0, low_open=True)
    inertia_kg_m2: float = param(0.0072442667, 'kg m^2',
                                 'Pendulum inertia I about its centre of mass (uniform rod: '
                                 'm_p L^2 / 3, to 8 digits)', low=0.0, high=100.0,
                                 low_open=True)
    damping_n_m_s: float = param(0.001, 'N m s/rad', 'Viscous pivot damping k_d', low=0.0,
                                 high=100.0)

    @property
    def pivot_inertia_kg_m2(self) -> float:
        """Inertia about the pivot, J = I + m_p L^2 (kg m^2)."""
        return self.inertia_kg_m2 + self.pendulum_mass_kg * self.half_length_m**2


@dataclass(frozen=True)
class ControllerConfig:
    """Controller choice and tuning (paper, Table I)."""

    controller_type: str = param('smc', '', 'ilqr: integral LQR, eq. (21); smc: integral '
                                 'sliding mode, eq. (17)', choices=('ilqr', 'smc'))
    q_diag: tuple[float, ...] = param(
        (0.01, 0.001, 0.05, 0.002, 0.1), 'mixed',
        'Diagonal of Q for [x, x_dot, theta, theta_dot, int x], eq. (15)', low=0.0,
        high=1e6, length=5)
    r: float = param(1.0, '(m/s^2)^-2', 'Control weight R, eq. (15)', low=1e-6, high=1e6)
    k_sw: float = param(1.0, 'm/s^2', 'Reaching-law gain k_sw, eq. (16)', low=1e-3,
                        high=1e3)
    alpha: float = param(0.7, '', 'Reaching-law power alpha, eq. (16)', low=0.0, high=1.0,
                         low_open=True, high_open=True)


@dataclass(frozen=True)
class EncoderConfig:
    """Encoder resolutions (paper, Section IV) and the calibration of the counts.

    The encoder driver turns counts into positions as
    x = cart_sign (counts - cart_zero_counts) / cart_counts_per_m and
    theta = pendulum_sign (counts - pendulum_upright_counts) 2 pi / pendulum_counts_per_rev,
    wrapped into [-pi, pi). The simulation's counts are zeroed at the cart's home and the
    upright pendulum (the defaults); docs/rig.md gives the procedure for a rig.
    """

    cart_counts_per_m: float = param(80000.0, 'counts/m', 'Cart encoder (RLC2HD) resolution',
                                     low=0.0, high=1e9, low_open=True,
                                     fixed=('plant_sim', 'encoder_driver', 'rig_bridge'))
    pendulum_counts_per_rev: float = param(
        1024.0, 'counts/rev', 'Pendulum encoder (RMB28AC) resolution', low=0.0, high=1e9,
        low_open=True, fixed=('plant_sim', 'encoder_driver', 'rig_bridge'))
    cart_zero_counts: float = param(0.0, 'counts', 'Cart count at the home position x = 0',
                                    low=-2.0**31, high=2.0**31, nodes=('encoder_driver',))
    cart_sign: float = param(1.0, '', '+1 or -1: the sign of x per count (which way is +x)',
                             low=-1.0, high=1.0, nodes=('encoder_driver',))
    pendulum_upright_counts: float = param(
        0.0, 'counts', 'Pendulum count at upright (theta = 0); an encoder zeroed while the '
        'pendulum hangs reads half a revolution here', low=-2.0**31, high=2.0**31,
        nodes=('encoder_driver',))
    pendulum_sign: float = param(1.0, '', '+1 or -1: the sign of theta per count (theta > 0 '
                                 'tilts the tip towards +x)', low=-1.0, high=1.0,
                                 nodes=('encoder_driver',))
    source: str = param('topic', '', 'Where the raw counts come from: topic (encoder/counts, '
                        'from plant_sim or rig_bridge), or a plugin of the '
                        'cip_ros.encoder_sources entry-point group', nodes=('encoder_driver',),
                        fixed=True)


@dataclass(frozen=True)
class StepperConfig:
    """Stepper motor, microstep driver and belt.

    Not in the paper; defaults for a 1.8 deg motor (Sanyo Denki 103H7123) at 16 microsteps
    on a 20-tooth GT2 pulley: 3200 microsteps per 40 mm, i.e. 80000 microsteps/m (12.5 um,
    the cart encoder's resolution). 1 m/s is 1500 rpm, where a NEMA 23 motor still has
    useful torque; 20 m/s^2 needs about 16 N on a 0.8 kg cart, 0.1 N m at the pulley, far
    below the motor's holding torque.
    """

    microsteps_per_m: float = param(80000.0, 'microsteps/m', 'Microsteps per metre of cart '
                                    'travel', low=0.0, high=1e8, low_open=True,
                                    fixed=('plant_sim', 'stepper_driver', 'rig_bridge'))
    max_velocity_m_s: float = param(1.0, 'm/s', 'Step-rate limit as cart speed', low=0.0,
                                    high=10.0, low_open=True,
                                    fixed=('plant_sim', 'stepper_driver', 'rig_bridge'))
    max_acceleration_m_s2: float = param(20.0, 'm/s^2', 'Acceleration limit (and braking '
                                         'deceleration)', low=0.0, high=1000.0, low_open=True,
                                         fixed=('plant_sim', 'stepper_driver', 'rig_bridge'))


@dataclass(frozen=True)
class EstimatorConfig:
    """State estimator from quantised encoder positions.

    Kalman tuning: the stepper imposes the applied acceleration, so the cart's unmodelled
    acceleration is small (0.02 m/s^2, of the order of one microstep of rounding per
    sample). The pendulum's is taken as about 10 % of the gravity and input terms near
    balance (|theta| ~ 0.01 rad, |u| ~ 0.5 m/s^2): 0.1 rad/s^2, room for a model error like
    the paper's nuts on the tip.
    """

    estimator_type: str = param('kalman', '', 'kalman: steady-state Kalman filter with the '
                                'known acceleration input; difference: filtered finite '
                                'differences', choices=('kalman', 'difference'))
    cart_accel_noise_m_s2: float = param(0.02, 'm/s^2', 'Kalman process noise: std of '
                                         'unmodelled cart acceleration', low=1e-6, high=1e3)
    pendulum_accel_noise_rad_s2: float = param(0.1, 'rad/s^2', 'Kalman process noise: std of '
                                               'unmodelled angular acceleration', low=1e-6,
                                               high=1e3)
    difference_cutoff_hz: float = param(30.0, 'Hz', 'Low-pass cutoff of the difference '
                                        'estimator (below half the sample rate)', low=0.0,
                                        low_open=True, high=5000.0)
    input_sync: str = param('auto', '', 'wait: hold a sample until the previous applied '
                            'acceleration is in; latest: use the newest; auto: wait in '
                            'lockstep mode', choices=('auto', 'wait', 'latest'))


@dataclass(frozen=True)
class SafetyConfig:
    """The fail-safe limits (cip_ros.core.safety; docs/safety.md).

    The rail is an assumption: the paper gives no rail length. The defaults take end stops
    at +-0.5 m and soft limits at +-0.45 m; the paper's stabilisation runs peak at 0.34 m
    (ILQR), so nominal runs never come near them.
    """

    fall_angle_rad: float = param(0.5, 'rad', '|theta| beyond which the pendulum counts as '
                                  'fallen: the controller trips and stops commanding',
                                  low=0.0, high=math.pi / 2, low_open=True,
                                  nodes=('controller',))
    arm_angle_rad: float = param(0.2, 'rad', 'Largest |theta| from which the controller arms',
                                 low=0.0, high=math.pi / 2, low_open=True,
                                 nodes=('controller',))
    arm_rate_rad_s: float = param(0.5, 'rad/s', 'Largest |theta_dot| from which the '
                                  'controller arms', low=0.0, high=100.0, low_open=True,
                                  nodes=('controller',))
    arm_speed_m_s: float = param(0.05, 'm/s', 'Largest cart speed from which the controller '
                                 'arms', low=0.0, high=10.0, low_open=True,
                                 nodes=('controller',))
    arm_on_start: bool = param(True, '', 'Arm on the first state estimate if that state is '
                               'safe (false: wait for the arm service)', nodes=('controller',),
                               fixed=True)
    state_timeout_s: float = param(0.2, 's', 'Real time: the controller trips when no state '
                                   'estimate has arrived for this long', low=0.001, high=10.0,
                                   nodes=('controller',))
    soft_limit_m: float = param(0.45, 'm', 'Cart rail soft limit |x|, inside the end stops: '
                                'the stepper brakes so the cart stops inside it, the '
                                'controller trips when its stopping point leaves it',
                                low=0.0, high=100.0, low_open=True,
                                nodes=('controller', 'stepper_driver'))
    rereference_m: float = param(0.01, 'm', "The stepper driver judges the rail limits by the "
                                 'microsteps it issued, referenced to the cart encoder; when '
                                 'the encoder differs by more than this (lost steps), it takes '
                                 "the encoder's position again (looked at every 10 samples)",
                                 low=0.0, high=1.0, low_open=True, nodes=('stepper_driver',))
    end_stop_m: float = param(0.5, 'm', '|x| of the rail end stops (assumed): the soft limit '
                              'must lie inside; plant_sim reports reaching one as an error',
                              low=0.0, high=100.0, low_open=True,
                              nodes=('controller', 'stepper_driver', 'plant_sim'))
    command_timeout_s: float = param(0.02, 's', 'Real time: the stepper driver ramps the cart '
                                     'to a stop at the acceleration limit when no valid '
                                     'command has come for this long', low=0.001, high=1.0,
                                     nodes=('stepper_driver',))
    max_input_age_s: float = param(0.1, 's', 'Real time: inputs whose stamp is older than '
                                   'this, or this far in the future, are rejected', low=0.001,
                                   high=10.0, nodes=LOOP)
    max_future_s: float = param(0.005, 's', "Stamps further ahead than this of the receiver's "
                                'clock (real time) or of the newest sample it knows '
                                '(lock-step) are rejected', low=0.0, high=1.0, nodes=LOOP)
    pulse_timeout_s: float = param(0.05, 's', "plant_sim's pulse generator (real time) ramps "
                                   'the step rate to 0 at stepper.max_acceleration_m_s2 once no '
                                   'stepper command has come for this long, counted in samples '
                                   '(0 = keep the last rate, as a bare pulse generator does; on a '
                                   'rig the device does this after rig.command_timeout_s)',
                                   low=0.0, high=10.0, nodes=('plant_sim',))
    stall_timeout_s: float = param(5.0, 's', 'plant_sim lock-step: end the run with an error '
                                   'when the loop has given no command for this long (0 = wait '
                                   'forever)', low=0.0, high=3600.0, nodes=('plant_sim',))
    max_push_rad_s: float = param(20.0, 'rad/s', 'plant_sim: largest |push| on the pendulum it '
                                  'accepts (a change of theta_dot)', low=0.0, high=1000.0,
                                  low_open=True, nodes=('plant_sim',))
    stop_on_record_loss: bool = param(False, '', 'Whether the cart is stopped when the recorder '
                                      'can no longer write (false: keep balancing, the record '
                                      'ends with an error)', nodes=('controller',))


@dataclass(frozen=True)
class SimConfig:
    """How plant_sim runs a simulated experiment."""

    duration_s: float = param(0.0, 's', 'Samples to run: 0 = the scenario duration, < 0 = '
                              'until stopped', low=-1.0, high=1e7)
    wait_for_subscribers: int = param(1, '', 'Subscribers of encoder/counts to wait for '
                                      'before the first sample (the encoder driver, plus a '
                                      'recorder)', low=1, high=100)
    resend_timeout_s: float = param(0.25, 's', 'Lock-step: resend a sample whose command has '
                                    'not come back after this long', low=0.001, high=60.0)
    hold_until_reply: bool = param(True, '', 'Real time: hold the pendulum at the initial '
                                   'state, publishing its encoder sample every 0.1 s, until a '
                                   'stepper command answers one (false starts at once)')


@dataclass(frozen=True)
class RecorderConfig:
    """What the recorder writes (docs/bags.md)."""

    bag_path: str = param('', '', 'Bag folder to create ("" = bags/cip_<date>_<time>); it must '
                          'not exist')
    storage: str = param('mcap', '', 'rosbag2 storage plugin', choices=('mcap', 'sqlite3'))
    compression: str = param('none', '', 'Chunk compression of an MCAP bag (zstd: about a '
                             'quarter of the size, docs/benchmarks.md); sqlite3 takes none',
                             choices=('none', 'zstd'))
    flush_period_s: float = param(0.25, 's', 'Close an MCAP chunk / commit a transaction this '
                                  'often; bounds the loss after a SIGKILL', low=0.01, high=10.0)
    metadata_json: str = param('{}', '', 'Run description stored in the bag (JSON object: '
                               'controller_type, alpha, scenario, mode, ...)')
    record_diagnostics: bool = param(True, '', 'Also record /diagnostics')
    record_ground_truth: bool = param(True, '', 'Also record ground_truth/state (plant_sim '
                                      'publishes it; a rig has none, and the recorder would '
                                      'wait recorder.match_timeout_s for it)')
    match_timeout_s: float = param(10.0, 's', 'How long to wait for every recorded topic to '
                                   'have a publisher before recording encoder/counts anyway',
                                   low=0.0, high=3600.0)
    settle_s: float = param(0.5, 's', 'Once every recorded topic has its publisher, how long to '
                            'wait before subscribing to encoder/counts (the plant waits for that '
                            "subscription): the time the publishers take to see the recorder's "
                            'subscriptions', low=0.0, high=60.0)


@dataclass(frozen=True)
class PlantEffects:
    """What the paper's rig has and the model lacks, simulated by the plant (off by default).

    Known to the simulated plant only, never to the controller or the estimator
    (docs/rig_like.md). All zero: the plant is the model of eqs. (1)-(4) driven by the
    stepper, as the paper's equations assume, to the last bit.
    """

    tip_mass_kg: float = param(0.0, 'kg', "Point mass at the pendulum tip (the paper's nuts), "
                               'at 2 L from the pivot: it moves the centre of mass and adds to '
                               'the mass and the inertia (config/nuts_on_tip.yaml holds the '
                               'fitted value)', low=0.0, high=10.0)
    coulomb_friction_n_m: float = param(0.0, 'N m', 'Coulomb friction torque of the pivot (on top '
                                        'of the viscous plant.damping_n_m_s); it also holds the '
                                        'pendulum at rest while gravity and the cart pull less',
                                        low=0.0, high=10.0)
    drive_lag_s: float = param(0.0, 's', 'Time constant of a first-order lag of the cart behind '
                               'the motor (belt compliance); 0 = the cart moves with the issued '
                               'microsteps', low=0.0, high=1.0)
    lost_steps_force_n: float = param(0.0, 'N', "Force on the cart (m_c a plus the pendulum's "
                                      'reaction) beyond which the motor slips: it follows the '
                                      'step rate only as fast as this force allows, the steps it '
                                      'misses are lost; 0 = never', low=0.0, high=10000.0)
    actuation_delay_samples: int = param(0, 'samples', 'Whole samples between a stepper command '
                                         'and the pulses it gives', low=0, high=100)
    cart_noise_counts: float = param(0.0, 'counts', 'Std of Gaussian noise added to the cart '
                                     'encoder position before quantisation', low=0.0,
                                     high=1000.0)
    pendulum_noise_counts: float = param(0.0, 'counts', 'Std of Gaussian noise added to the '
                                         'pendulum encoder angle before quantisation', low=0.0,
                                         high=1000.0)
    sample_jitter_s: float = param(0.0, 's', 'Std of the jitter of the encoder sampling instant '
                                   '(Gaussian, clipped to half a sample)', low=0.0, high=0.001)
    seed: int = param(0, '', 'Seed of the noise and jitter (the same seed, the same run)',
                      low=0, high=2**31 - 1)


@dataclass(frozen=True)
class RigConfig:
    """The serial link to the rig's device (docs/device_protocol.md, docs/rig.md)."""

    port: str = param('/dev/ttyACM0', '', 'Serial device of the rig (a USB CDC port, or the pty '
                      'virtual_rig prints)')
    baud_rate: int = param(2000000, 'baud', 'Line rate of a UART bridge (USB CDC ignores it); '
                           'at least 1 Mbaud for a 1 kHz STATE stream', low=9600, high=12000000)
    protocol_version: int = param(1, '', 'Device protocol version the bridge speaks; a device '
                                  'that reports another is refused at configure', low=1,
                                  high=255)
    command_timeout_s: float = param(0.02, 's', 'The device ramps the cart to a stop and '
                                     'disables the outputs when no valid command has come for '
                                     'this long (sent in CONFIG)', low=0.002, high=1.0)
    lost_after_s: float = param(0.1, 's', 'No STATE from the device for this long: the device '
                                'is lost and the bridge goes to its error path', low=0.005,
                                high=10.0)
    reply_timeout_s: float = param(0.5, 's', 'How long the bridge waits for the reply to a '
                                   'request (IDENTIFY, CONFIG, ARM, DISARM)', low=0.01,
                                   high=10.0)
    end_stop_mode: str = param('stop', '', 'What the device does when the cart reaches an end '
                               'stop (sent in CONFIG): stop: rate 0 and outputs off at once; '
                               'ramp: the stop ramp, for rails with braking room beyond the '
                               'switches', choices=('stop', 'ramp'))
    rearm: bool = param(True, '', 'Arm the device again on the first stepper command after it '
                        'disarmed itself on its command timeout, if that command starts from '
                        'rest (false: only an activate arms it)')
    direction_check_m: float = param(0.005, 'm', 'Cart travel (by the steps issued) over which '
                                     'the bridge compares the motion of the calibrated cart '
                                     'position with the steps: an opposite sign '
                                     '(encoder.cart_sign or the driver direction wrong) or a '
                                     'ratio outside 1/2 to 2 disarms the device', low=0.0005,
                                     high=0.1)
    handoff: str = param('task', '', 'How frames reach the executor from the serial reader '
                         'thread: task: an executor task per burst of frames; timer: a queue '
                         'drained at the sample rate', choices=('task', 'timer'))


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time scheduling of a process's loop threads (docs/realtime.md).

    A process takes the values its loop nodes are given (a process of the recorder alone
    keeps normal scheduling); set them for every node, with ``-p`` or under ``/**``.
    """

    priority: int = param(0, '', "Real-time priority of the loop's threads (the executor, "
                          "the DDS receive threads of its topics, a rig's serial reader); 0 = "
                          'off, normal scheduling. Refused by the system: one line naming the '
                          'fix, a WARN on /diagnostics, and the loop runs on', low=0, high=98,
                          fixed=True)
    policy: str = param('fifo', '', 'Real-time class: fifo (SCHED_FIFO) or rr (SCHED_RR)',
                        choices=('fifo', 'rr'), fixed=True)
    cpu: int = param(-1, '', "The CPU the loop's threads run on (-1 = any); keep other work "
                     'off it', low=-1, high=1023, fixed=True)
    lock_memory: bool = param(True, '', "With priority > 0: lock the process's memory "
                              '(mlockall) and fault in a heap reserve before the loop starts',
                              fixed=True)


@dataclass(frozen=True)
class Config:
    """Everything a run needs: the top-level settings and one section per subject."""

    sample_rate_hz: float = param(1000.0, 'Hz', 'Loop rate (paper: 0.001 s sampling)', low=1.0,
                                  high=10000.0, nodes=('plant_sim', 'state_estimator',
                                                       'controller', 'stepper_driver',
                                                       'rig_bridge'), fixed=True)
    mode: str = param('lockstep', '', 'lockstep: the simulation advances when the command is '
                      'back, on simulated time (/clock); realtime: the wall clock, with every '
                      'wall-clock safety check on (always on a rig)',
                      choices=('lockstep', 'realtime'), nodes=(*DEVICES, *LOOP, 'recorder'),
                      fixed=True)
    scenario: str = param('stabilization', '', 'Scenario of the scenarios file: plant_sim '
                          'takes its initial state and duration, the stepper driver injects '
                          'its matched disturbance d_m(t)', nodes=('plant_sim', 'stepper_driver'),
                          fixed=True)
    scenario_file: str = param('', '', 'Scenarios file ("" = the packaged '
                               'config/scenarios.yaml)', nodes=('plant_sim', 'stepper_driver'),
                               fixed=True)
    diagnostics_period_s: float = param(1.0, 's', 'Period of the /diagnostics status',
                                        low=0.05, high=60.0, nodes=NODES, fixed=True)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    model: PhysicalParameters = field(default_factory=PhysicalParameters)
    plant: PhysicalParameters = field(default_factory=PhysicalParameters)
    effects: PlantEffects = field(default_factory=PlantEffects)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    stepper: StepperConfig = field(default_factory=StepperConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)

    @property
    def dt_s(self) -> float:
        """Sample time (s)."""
        return 1.0 / self.sample_rate_hz


class Section(NamedTuple):
    """A section of Config: its parameter-name prefix and the nodes that read it."""

    prefix: str
    nodes: tuple[str, ...]


SECTIONS: dict[str, Section] = {
    'controller': Section('', ('controller',)),
    'model': Section('model.', ('controller', 'state_estimator')),
    'plant': Section('plant.', ('plant_sim',)),
    'effects': Section('effects.', ('plant_sim',)),
    'encoder': Section('encoder.', ('plant_sim', 'encoder_driver', 'state_estimator',
                                    'rig_bridge')),
    'stepper': Section('stepper.', ('plant_sim', 'controller', 'stepper_driver',
                                    'rig_bridge')),
    'estimator': Section('estimator.', ('state_estimator',)),
    'safety': Section('safety.', ()),
    'sim': Section('sim.', ('plant_sim',)),
    'recorder': Section('recorder.', ('recorder',)),
    'rig': Section('rig.', ('rig_bridge',)),
    'realtime': Section('realtime.', NODES),
}
"""Sections of Config; top-level fields of Config name their nodes themselves."""


class ParameterSpec(NamedTuple):
    """One flat configuration parameter, as a node declares it.

    ``kind`` is the ROS parameter type: ``double``, ``integer``, ``bool``, ``string`` or
    ``double_array``.
    """

    name: str
    default: Any
    units: str
    description: str
    low: float | None
    high: float | None
    low_open: bool
    high_open: bool
    choices: tuple[str, ...] | None
    length: int | None
    kind: str
    nodes: tuple[str, ...]
    fixed: bool | tuple[str, ...]

    def fixed_in(self, node: str) -> bool:
        """Whether ``node`` refuses a change of this parameter at runtime."""
        return self.fixed is True or (isinstance(self.fixed, tuple) and node in self.fixed)

    def limits(self) -> str:
        """The valid range as text, e.g. ``> 0, < 1`` or ``one of ilqr, smc``."""
        parts = []
        if self.low is not None:
            parts.append(f'{">" if self.low_open else ">="} {self.low:g}')
        if self.high is not None:
            parts.append(f'{"<" if self.high_open else "<="} {self.high:g}')
        if self.choices:
            parts.append('one of ' + ', '.join(self.choices))
        if self.length:
            parts.append(f'{self.length} entries')
        return ', '.join(parts)


def _kind(default: Any) -> str:
    if isinstance(default, bool):
        return 'bool'
    if isinstance(default, int):
        return 'integer'
    if isinstance(default, float):
        return 'double'
    if isinstance(default, str):
        return 'string'
    return 'double_array'


def _field_specs(cls: type, prefix: str, nodes: tuple[str, ...]) -> list[ParameterSpec]:
    specs = []
    instance = cls()
    for f in dataclasses.fields(cls):
        if 'units' not in f.metadata:
            continue
        m = f.metadata
        default = getattr(instance, f.name)
        specs.append(ParameterSpec(prefix + f.name, default, m['units'], m['description'],
                                   m['low'], m['high'], m['low_open'], m['high_open'],
                                   m['choices'], m['length'], _kind(default),
                                   m['nodes'] or nodes, m['fixed']))
    return specs


def _all_specs() -> dict[str, ParameterSpec]:
    specs = _field_specs(Config, '', ())
    for name, section in SECTIONS.items():
        cls = type(getattr(Config(), name))
        specs.extend(_field_specs(cls, section.prefix, section.nodes))
    return {s.name: s for s in specs}


ALL_SPECS: dict[str, ParameterSpec] = _all_specs()
"""Every parameter of cip_ros, by its flat name."""


def parameter_specs(*sections: str) -> list[ParameterSpec]:
    """Flat parameter specs of the named sections ('top': the top-level fields)."""
    out: list[ParameterSpec] = []
    for section in sections:
        if section == 'top':
            out.extend(_field_specs(Config, '', ()))
            continue
        if section not in SECTIONS:
            raise ConfigError(f'unknown configuration section {section!r}; known: '
                              f'{", ".join(SECTIONS)}')
        s = SECTIONS[section]
        out.extend(_field_specs(type(getattr(Config(), section)), s.prefix, s.nodes))
    return out


def node_specs(node: str) -> list[ParameterSpec]:
    """The parameters ``node`` declares, in the order of the configuration."""
    if node not in NODES:
        raise ConfigError(f'unknown node {node!r}; known: {", ".join(NODES)}')
    return [s for s in ALL_SPECS.values() if node in s.nodes]


def check_value(spec: ParameterSpec, value: Any) -> Any:
    """Return ``value`` converted to the spec's type, or raise ConfigError.

    An integer given for a double is taken as that number on purpose (``r: 2`` is 2.0),
    the same at start-up and at runtime. The message names the parameter, the value and
    the limit it breaks.
    """
    name = spec.name
    if value is None:  # YAML's null, or an empty list (rcl gives [] no type, so no value)
        need = {'bool': 'true or false', 'string': 'a string',
                'double_array': f'a list of {spec.length} numbers'}.get(spec.kind, 'a number')
        raise ConfigError(f'{name} has no value (empty, null or []); it must be {need}')
    if spec.kind == 'bool':
        if not isinstance(value, bool):
            raise ConfigError(f'{name} = {value!r} must be true or false')
        return value
    if spec.kind == 'string':
        if not isinstance(value, str):
            raise ConfigError(f'{name} = {value!r} must be a string')
        if spec.choices is not None and value not in spec.choices:
            raise ConfigError(f'{name} = {value!r} is not one of {", ".join(spec.choices)}')
        return value
    if spec.kind == 'double_array':
        if isinstance(value, (str, bytes)) or not hasattr(value, '__len__'):
            raise ConfigError(f'{name} = {value!r} must be a list of {spec.length} numbers')
        if len(value) != spec.length:
            raise ConfigError(f'{name} = {list(value)!r} has {len(value)} entries; it needs '
                              f'exactly {spec.length}')
        return tuple(_check_number(spec, f'{name}[{i}]', v) for i, v in enumerate(value))
    number = _check_number(spec, name, value)
    if spec.kind == 'integer':
        if number != int(number):
            raise ConfigError(f'{name} = {value!r} must be a whole number')
        return int(number)
    return number


def _check_number(spec: ParameterSpec, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f'{name} = {value!r} is not a number')
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(f'{name} = {value!r} is not finite')
    if spec.low is not None:
        if spec.low_open and not number > spec.low:
            raise ConfigError(f'{name} = {value!r} must be > {spec.low:g}')
        if not spec.low_open and not number >= spec.low:
            raise ConfigError(f'{name} = {value!r} must be >= {spec.low:g}')
    if spec.high is not None:
        if spec.high_open and not number < spec.high:
            raise ConfigError(f'{name} = {value!r} must be < {spec.high:g}')
        if not spec.high_open and not number <= spec.high:
            raise ConfigError(f'{name} = {value!r} must be <= {spec.high:g}')
    return number


def check_consistent(config: Config) -> None:
    """Checks that involve two parameters; ConfigError names both and their values."""
    s, dt = config.safety, config.dt_s
    if not s.arm_angle_rad < s.fall_angle_rad:
        raise ConfigError(f'safety.arm_angle_rad = {s.arm_angle_rad!r} must be < '
                          f'safety.fall_angle_rad = {s.fall_angle_rad!r}: an armed controller '
                          f'would trip at once')
    if not s.soft_limit_m < s.end_stop_m:
        raise ConfigError(f'safety.soft_limit_m = {s.soft_limit_m!r} must be < '
                          f'safety.end_stop_m = {s.end_stop_m!r}: a soft limit at or beyond '
                          f'the end stops would let the cart hit them')
    nyquist = 0.5 * config.sample_rate_hz
    if not config.estimator.difference_cutoff_hz < nyquist:
        raise ConfigError(f'estimator.difference_cutoff_hz = '
                          f'{config.estimator.difference_cutoff_hz!r} must be below half of '
                          f'sample_rate_hz = {config.sample_rate_hz!r} ({nyquist:g} Hz)')
    for name in ('command_timeout_s', 'state_timeout_s', 'max_input_age_s'):
        value = getattr(s, name)
        if not value >= 2.0 * dt:
            raise ConfigError(f'safety.{name} = {value!r} s must be at least two samples '
                              f'({2.0 * dt:g} s at sample_rate_hz = {config.sample_rate_hz:g})')
    if s.pulse_timeout_s and not s.pulse_timeout_s >= 2.0 * dt:
        raise ConfigError(f'safety.pulse_timeout_s = {s.pulse_timeout_s!r} s must be 0 or at '
                          f'least two samples ({2.0 * dt:g} s)')
    for name in ('cart_sign', 'pendulum_sign'):
        if getattr(config.encoder, name) not in (-1.0, 1.0):
            raise ConfigError(f'encoder.{name} = {getattr(config.encoder, name)!r} must be '
                              f'+1 or -1')
    recorder = config.recorder
    if recorder.storage == 'sqlite3' and recorder.compression != 'none':
        raise ConfigError(f'recorder.compression = {recorder.compression!r} needs '
                          f'recorder.storage = mcap (sqlite3 bags have no chunks to compress)')


def to_flat(config: Config) -> dict[str, Any]:
    """Flatten a Config into ROS-style parameter names and values."""
    flat: dict[str, Any] = {}
    for f in dataclasses.fields(Config):
        if f.name not in SECTIONS:
            flat[f.name] = getattr(config, f.name)
    for section, s in SECTIONS.items():
        for key, value in dataclasses.asdict(getattr(config, section)).items():
            flat[s.prefix + key] = value
    return flat


def _locations() -> dict[str, tuple[str | None, str]]:
    """Map each flat name to (section or None for top level, field name)."""
    where: dict[str, tuple[str | None, str]] = {}
    for f in dataclasses.fields(Config):
        if f.name not in SECTIONS:
            where[f.name] = (None, f.name)
    for section, s in SECTIONS.items():
        for f in dataclasses.fields(type(getattr(Config(), section))):
            where[s.prefix + f.name] = (section, f.name)
    return where


_LOCATIONS = _locations()


def from_flat(values: Mapping[str, Any], base: Config | None = None, *,
              ignore_unknown: bool = False) -> Config:
    """Build a validated Config from flat parameter names, over ``base``.

    Raises
    ------
    ConfigError
        On an unknown name (unless ``ignore_unknown``), an invalid value, or values that
        contradict each other (:func:`check_consistent`).
    """
    base = base or Config()
    sections: dict[str, dict[str, Any]] = {}
    top: dict[str, Any] = {}
    for name, value in values.items():
        if name not in _LOCATIONS:
            if ignore_unknown:
                continue
            raise ConfigError(f'unknown parameter {name!r}{suggestion(name)}')
        checked = check_value(ALL_SPECS[name], value)
        section, key = _LOCATIONS[name]
        if section is None:
            top[key] = checked
        else:
            sections.setdefault(section, {})[key] = checked
    replaced = {s: dataclasses.replace(getattr(base, s), **u) for s, u in sections.items()}
    config = dataclasses.replace(base, **top, **replaced)
    check_consistent(config)
    return config


def suggestion(name: str) -> str:
    """'' or '; did you mean ...?' with the closest known parameter names."""
    import difflib
    close = difflib.get_close_matches(name, ALL_SPECS, n=2, cutoff=0.75)
    return f'; did you mean {" or ".join(close)}?' if close else ''


def _flatten(tree: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f'{prefix}{key}.'))
        else:
            flat[f'{prefix}{key}'] = value
    return flat


def ros_parameters(document: Mapping[str, Any], node_name: str | None = None) -> dict[str, Any]:
    """Flat parameters of a ROS 2 parameters-file document.

    Blocks apply in file order, as rcl applies them: ``/**`` and the block of
    ``node_name`` (with or without a leading slash).
    """
    flat: dict[str, Any] = {}
    for key, block in document.items():
        names = {'/**', node_name, f'/{node_name}'} if node_name else {'/**'}
        if key not in names:
            continue
        if not isinstance(block, Mapping) or not isinstance(block.get('ros__parameters'),
                                                            Mapping):
            raise ConfigError(f'block {key!r} has no ros__parameters mapping')
        flat.update(_flatten(block['ros__parameters']))
    return flat


MAX_YAML_BYTES = 16 << 20
"""Largest YAML file :func:`read_yaml` reads: far above any parameters file or bag metadata,
low enough that a wrong path (a device, a bag's storage file) is refused, not read whole."""


def read_text(path: Path, what: str) -> str:
    """A UTF-8 text file of at most MAX_YAML_BYTES; ConfigError names it and the problem.

    Unreadable, a folder, too large, not UTF-8 (the first bad byte and its offset).
    """
    if path.is_dir():
        raise ConfigError(f'{what} {path} is a folder, not a file')
    try:
        with path.open('rb') as stream:
            data = stream.read(MAX_YAML_BYTES + 1)
    except OSError as err:
        raise ConfigError(f'cannot read {what} {path}: {err.strerror or err}') from err
    if len(data) > MAX_YAML_BYTES:
        raise ConfigError(f'{what} {path} is larger than {MAX_YAML_BYTES >> 20} MB')
    try:
        return data.decode('utf-8')
    except UnicodeDecodeError as err:
        raise ConfigError(f'{what} {path} is not UTF-8 text (byte 0x{data[err.start]:02x} '
                          f'at offset {err.start})') from err


def read_yaml(path: Path, what: str, loader: Any = yaml.SafeLoader) -> Any:
    """Parse a UTF-8 YAML file; ConfigError names the file, what it was meant to be, and why.

    ``loader``: a safe loader class (yaml.CSafeLoader where speed matters).

    Every way a file can fail is one such error: those of :func:`read_text`, not YAML,
    nested too deeply, or holding a value YAML resolves but cannot build (``2020-13-45``
    as a date).
    """
    text = read_text(path, what)
    try:
        return yaml.load(text, Loader=loader)
    except yaml.YAMLError as err:  # one line: the parser's message spans several
        raise ConfigError(f'{what} {path} is not valid YAML: {" ".join(str(err).split())}') \
            from err
    except RecursionError as err:
        raise ConfigError(f'{what} {path} is not valid YAML: it nests too deeply') from err
    except (ValueError, OverflowError) as err:
        raise ConfigError(f'{what} {path} is not valid YAML: {err}') from err


def load_config(path: str | Path, base: Config | None = None) -> Config:
    """Load a Config from a ROS 2 parameters file or a plain nested YAML mapping."""
    path = Path(path)
    document = read_yaml(path, 'configuration file')
    if document is None:
        return base or Config()
    if not isinstance(document, Mapping):
        raise ConfigError(f'configuration file {path} must hold a mapping, not '
                          f'{type(document).__name__}')
    try:
        if any(isinstance(v, Mapping) and 'ros__parameters' in v for v in document.values()):
            flat = ros_parameters(document)
        else:
            flat = _flatten(document)
        return from_flat(flat, base)
    except ConfigError as err:
        raise ConfigError(f'{path}: {err}') from err
