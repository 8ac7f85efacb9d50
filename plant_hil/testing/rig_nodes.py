"""The rig's set-up and its nodes: scenario and ECU calibration, the ECU (process or thread), the vehicle or
stimulus node in lockstep or real time, the tap every frame passes, the listener. ``Rig`` (``plant_hil.testing.rig``)
is built on :class:`RigNodes`; what a test calls is there.
"""

from __future__ import annotations

import functools
import threading
import time

import can

from ecu.comms import codec, dbc
from ecu.comms.bus import open_bus
from ecu.comms.codec import EcuMode
from ecu.typed_config import load_toml
from plant_hil.testing.rig_config import Hit, RigError, load_ecu_build
from plant_hil.testing.rig_files import deep_merge, dumps
from plant_hil.testing.rt_rig import RealTimeSide
from plant_hil.testing.watch import RigEvent
from plant_hil.vehicle.scenario import Scenario, resolve_scenario_path, scenario_from_mapping
from plant_hil.vehicle.scenario4w import VEHICLE_KIND as FOUR_WHEEL
from plant_hil.vehicle.scenario4w import FourWheelScenario, scenario4w_from_mapping

_WATCHED = frozenset({"VehicleTruth", "VehicleTruth4W", "EcuTiming"})


@functools.cache
def _cycle_count_max() -> int:
    return int(dbc.message("EcuTiming").get_signal_by_name("CycleCount").maximum)


@functools.cache
def _timing_step() -> int:
    """ECU cycles between two EcuTiming frames (their cycle times in the DBC)."""
    return max(1, round(dbc.cycle_time_s("EcuTiming") / dbc.cycle_time_s("BrakeCmd")))


class Tap:
    """The lockstep node's bus: every frame it sends or reads goes past the rig first."""

    def __init__(self, rig: RigNodes, bus: can.BusABC):
        self.rig = rig
        self.bus = bus
        self._brake_id = dbc.frame_id(rig.command_frame)
        self._tick_id = dbc.frame_id("LockstepTick")
        self.channel_info = getattr(bus, "channel_info", "tap")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        rig = self.rig
        t = rig._now_node(None)
        out = rig.il.rewrite(msg, t)
        if out is None:  # stopped: in lockstep the ECU still cycles on the tick (an empty cycle, as in real time)
            return
        self.bus.send(out)
        if out.arbitration_id == self._tick_id:
            rig._ticks += 1
        rig._observe(out, t)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next command frame (BrakeCmd, four wheels: BrakePressureCmd); every other frame read on the way is
        observed and not returned (with timeout 0: whatever is queued, up to the first command)."""
        deadline = time.monotonic() + (timeout or 0.0)
        rig = self.rig
        for _ in range(1_000_000):  # bounded: a flood of other frames cannot hold the node here forever
            msg = self.bus.recv(max(deadline - time.monotonic(), 0.0))
            if msg is None:
                if timeout and rig.mode == "lockstep":  # the lockstep node waited for the ECU's answer
                    rig._no_answer(timeout)
                return None
            rig._observe(msg, rig._now_node(msg))
            if msg.arbitration_id == self._brake_id:
                return msg
        return None

    def shutdown(self) -> None:
        pass


class RigNodes(RealTimeSide):
    """Set-up, node threads and frame observation of a :class:`plant_hil.testing.rig.Rig` (its base class)."""

    # ------------------------------------------------------------------ set up
    def _load(self) -> None:
        cfg = self.config
        path = resolve_scenario_path(cfg.scenario)
        if not path.is_file():
            from plant_hil import data as shipped

            raise RigError(f"scenario {str(cfg.scenario)!r}: no such file; expected {shipped.expected('scenario')}")
        data = load_toml(path)
        data.setdefault("name", path.stem)
        data = deep_merge(data, cfg.scenario_overrides)
        self.scenario_path = path
        self.four_wheel = data.get("vehicle") == FOUR_WHEEL
        if self.four_wheel:
            self._check_four_wheel()
            self.scenario: Scenario | FourWheelScenario = scenario4w_from_mapping(data, source=str(path))
        else:
            if cfg.sensor_faults is not None:
                raise RigError("sensor_faults: the wheel-sensor faults of the four-wheel vehicle; for the quarter "
                               f"car ({path.name}) use the vehicle's [faults] or link_faults")
            self.scenario = scenario_from_mapping(data, source=str(path))
        # the frames that tell this rig's story: the ECU's command and the vehicle's ground truth
        from plant_hil.nodes.vehicle4w_node import vehicle_node_class

        self.command_frame = vehicle_node_class(self.four_wheel).COMMAND_FRAME
        self.truth_frame = "VehicleTruth4W" if self.four_wheel else "VehicleTruth"
        self.vehicle_frames = (("WheelSpeedFront", "WheelSpeedRear", "Inertial") if self.four_wheel
                               else ("WheelSpeed",))
        #: the sensor frame whose arrival releases the ECU's real-time cycle (its application's ``sync_frame``)
        self.sync_frame = "WheelSpeedRear" if self.four_wheel else "WheelSpeed"
        self.period_s = self.scenario.run.control_period_s
        self._scenario_data = data
        tables = ("controller", "safety", "abs") if self.four_wheel else ("controller", "safety")
        ecu_doc = {"run": {"control_period_s": self.period_s}}
        for t in tables:
            ecu_doc[t] = deep_merge(data.get(t, {}), cfg.ecu_overrides.get(t, {}))
        unknown = set(cfg.ecu_overrides) - set(tables)
        if unknown:
            raise RigError(f"ecu_overrides: only {' and '.join(f'[{t}]' for t in tables)} tables for this "
                           f"{'four-wheel' if self.four_wheel else 'quarter-car'} scenario, got {sorted(unknown)}")
        self.ecu_config_path = self.workdir / "ecu_config.toml"
        self.ecu_config_path.write_text(dumps(ecu_doc))
        from ecu.process_files import load_configs

        self.ecu_controller_config, self.ecu_safety = load_configs(self.ecu_config_path)  # ConfigError if bad
        self.ecu_four_wheel = None
        if self.four_wheel:  # checked now, before anything starts; the ECU is built from it (ecu.build4w)
            from ecu.build4w import load_four_wheel_ecu_config

            self.ecu_four_wheel = load_four_wheel_ecu_config(self.ecu_config_path)

    def _check_four_wheel(self) -> None:
        """What the rig does not offer with the four-wheel vehicle, said before anything starts."""
        cfg = self.config
        if cfg.link_faults and cfg.plant != "vehicle":
            raise RigError(f"link_faults: the vehicle's fault-insertion unit; plant {cfg.plant!r} has none (use "
                           "plant='vehicle')")

    @property
    def bus_spec(self) -> str:
        return self._host.spec

    def open_bus(self, **kw) -> can.BusABC:
        """Another connection to the rig's bus (shut down with the rig)."""
        return self._open(**kw)

    def _open(self, **kw) -> can.BusABC:
        bus = open_bus(self._host.spec, **kw)
        self._buses.append(bus)
        return bus

    def _processes(self):
        if self._procs is None:
            from plant_hil.runs.processes import ProcessSet

            self._procs = ProcessSet(self.workdir)
        return self._procs

    def _start_ecu(self) -> None:
        cfg = self.config
        if cfg.ecu_build and not self._host.in_process and self.mode == "lockstep":
            raise RigError(f"ecu build {cfg.ecu_build!r} runs in-process in lockstep: use the virtual bus for it "
                           f"(bus here: {self._host.spec}), or real time")
        if self._host.in_process:
            from ecu.runtime import run_lockstep

            self.ecu_app = app = self._ecu_application()
            bus = self._open(can_filters=dbc.can_filters(*getattr(app, "rx_frames", ("WheelSpeed",)), "LockstepTick"))

            def run_ecu():
                try:
                    outcome = run_lockstep(app, bus, stop=self._ecu_stop.is_set, idle_timeout_s=3600.0, poll_s=0.01)
                except SystemExit as exc:
                    self._fail("ECU", f"exited with status {exc.code} in its cycle {app.cycle_count}",
                               app.cycle_count * self.period_s)
                    return
                except BaseException as exc:  # noqa: BLE001 - the ECU build's crash is the test's verdict
                    self._fail("ECU", f"crashed in its cycle {app.cycle_count}: {type(exc).__name__}: {exc}",
                               app.cycle_count * self.period_s)
                    return
                if not self._ecu_stop.is_set():
                    self._fail("ECU", f"stopped cycling in its cycle {app.cycle_count} ({outcome.reason}"
                                      f"{': ' + outcome.error if outcome.error else ''})", app.cycle_count * self.period_s)
            th = threading.Thread(target=run_ecu, name="rig-ecu", daemon=True)
            th.start()
            self._ecu_thread = th
            return
        duration = self.scenario.run.max_time_s * 3 + 600
        argv = ["--bus", self._host.spec, "--mode", self.mode, "--controller", cfg.controller,
                "--config", str(self.ecu_config_path), "--duration-s", str(duration), "--idle-timeout-s", "3600"]
        if self.four_wheel:
            argv += ["--vehicle", "four_wheel"]
        if self.mode == "realtime":
            argv += self._ecu_rt_args()
        # another build: the same ECU process with its application class (plant_hil.testing.ecu_build_main)
        argv = (["-m", "plant_hil.testing.ecu_build_main", cfg.ecu_build] if cfg.ecu_build else ["-m", "ecu"]) + argv
        try:  # in real time the rig's tap and probes start while the ECU imports: _ecu_ready waits for it
            self.ecu_child = self._processes().start("ecu", argv, ready_timeout_s=cfg.ready_timeout_s,
                                                     defer_ready=self.mode == "realtime")
        except Exception as exc:  # noqa: BLE001 - process boundary: whatever the child's start raised, name the bus
            raise RigError(f"ECU did not start on {self._host.spec}: {exc}") from exc

    def _ecu_ready(self) -> None:
        """Wait for the ECU process's ready file, where its start did not (nothing for an in-process ECU)."""
        child = getattr(self, "ecu_child", None)
        if child is None:
            return
        try:
            self._processes().wait_ready(child)
        except Exception as exc:  # noqa: BLE001 - process boundary, as in _start_ecu
            raise RigError(f"ECU did not start on {self._host.spec}: {exc}") from exc

    def _ecu_application(self):
        """The in-process ECU: the quarter car's or the four-channel one, or the test's build of either."""
        cfg = self.config
        if self.ecu_four_wheel is not None:
            from ecu.app4w import FourWheelEcuApplication
            from ecu.build4w import build_four_wheel_ecu

            cls = load_ecu_build(cfg.ecu_build, FourWheelEcuApplication) if cfg.ecu_build else FourWheelEcuApplication
            return build_four_wheel_ecu(self.ecu_four_wheel, cfg.controller, build=cls)
        from ecu.app import EcuApplication

        cls = load_ecu_build(cfg.ecu_build) if cfg.ecu_build else EcuApplication
        return cls(self.ecu_controller_config, cfg.controller, self.ecu_safety)

    def _link_faults(self):
        if not self.config.link_faults:
            return None
        from plant_hil.nodes.link_faults import link_faults_from_mapping

        return link_faults_from_mapping(self.config.link_faults, source="RigConfig.link_faults")

    def _setup_stimulus(self) -> None:
        """The stimulus node's frames: the sensor frames of the car at the scenario's start, a test's
        ``stimulus`` values laid over them signal by signal (a frame of its own is added whole)."""
        base = self._stimulus_4w() if self.four_wheel else self._stimulus_quarter_car()
        stim = {**base, **{n: {**base.get(n, {}), **dict(v)} for n, v in self.config.stimulus.items()}}
        for name, values in stim.items():
            if name not in self.il.frames:
                self.il.add(name, values)

    def _stimulus_quarter_car(self) -> dict[str, dict[str, float]]:
        """The quarter car's WheelSpeed at the scenario's initial speed, the wheel rolling free, the driver's
        demand applied (the run starts braking)."""
        sc = self.scenario
        v = sc.run.initial_speed_mps
        return {"WheelSpeed": {"SensorStatus": 1, "VehicleSpeed_mps": v,
                               "WheelSpeed_radps": v / sc.vehicle.wheel_radius_m,
                               "BrakeDemand_Nm": sc.driver.brake_demand_nm}}

    def _stimulus_4w(self) -> dict[str, dict[str, float]]:
        """The four-wheel rig's sensor frames, as the car sends them rolling unbraked at the scenario's initial
        speed on the calibration's tyres: every wheel at v / r, no pedal, the inertial sensor level and still."""
        sc = self.scenario
        w = sc.run.initial_speed_mps / sc.chassis.wheel_radius_m
        return {"WheelSpeedFront": {"WheelValidFL": 1, "WheelValidFR": 1, "PressureValid": 1,
                                    "WheelSpeedFL_radps": w, "WheelSpeedFR_radps": w, "MasterCylPressure_bar": 0.0},
                "WheelSpeedRear": {"WheelValidRL": 1, "WheelValidRR": 1, "WheelSpeedRL_radps": w,
                                   "WheelSpeedRR_radps": w},
                "Inertial": {"InertialStatus": 1, "AccelX_mps2": 0.0, "AccelY_mps2": 0.0, "YawRate_radps": 0.0}}

    def _start_lockstep(self) -> None:
        bus = self._open()  # every frame (the tap sorts them)
        tap = Tap(self, bus)
        if self.config.plant == "vehicle":
            from plant_hil.nodes.vehicle4w_node import vehicle_node

            faults = None
            if self.config.sensor_faults is not None:  # refused on the quarter car when the rig was configured
                from plant_hil.faults.wheel_sensor import load_sensor_faults

                faults = load_sensor_faults(self.config.sensor_faults, self.period_s)
            self.node = vehicle_node(self.scenario, tap, sensor_faults=faults,
                                     lockstep_timeout_s=self.config.answer_timeout_s, link_faults=self._link_faults())
            self._vehicle_tap = tap
            target = self._vehicle_loop
        else:
            self._setup_stimulus()
            self._tap = tap
            target = self._stimulus_loop
        who = "vehicle" if self.config.plant == "vehicle" else "stimulus node"
        th = threading.Thread(target=self._guard(target, who), name="rig-lockstep", daemon=True)
        self._threads.append(th)
        th.start()
        # Wait until the node stands at period 0.
        with self._cv:
            end = time.monotonic() + self.config.ready_timeout_s
            while not self._paused and not self._ended:
                if time.monotonic() > end:
                    raise RigError("lockstep node did not reach period 0")
                self._cv.wait(0.1)
        self._raise_node_error()

    def _start_realtime(self) -> None:
        self._start_realtime_processes()

    def _guard(self, fn, who: str):
        def run(*a):
            try:
                fn(*a)
            except BaseException as exc:  # noqa: BLE001 - handed to the test thread
                t = self._now_node(None)
                with self._cv:
                    self._error = exc
                    self._ended = self._ended or f"the {who} failed at {t:.3f} s: {type(exc).__name__}: {exc}"
                    self.events.append(RigEvent(t, f"the {who}", f"failed: {type(exc).__name__}: {exc}", True))
                    self._cv.notify_all()
        return run

    # ------------------------------------------------------------------ watching the participants
    def _fail(self, who: str, what: str, time_s: float | None = None) -> None:
        """A fatal event: the running test fails with it (any thread)."""
        t = self._now_node(None) if time_s is None else time_s
        ev = RigEvent(t, who, what, True)
        with self._cv:
            if self._closing:
                return
            self.events.append(ev)
            if self._fatal is None:
                self._fatal = ev
            self._ended = self._ended or f"{who} {what}"
            self._cv.notify_all()

    def _poll_ecu(self) -> None:
        """An ECU process that has exited is a fatal event (its status, its last stderr lines)."""
        child = getattr(self, "ecu_child", None)
        if child is None or self._closing or self._fatal is not None:
            return
        rc = child.proc.poll()
        if rc is None:
            return
        from plant_hil.runs.processes import tail

        how = f"was killed by signal {-rc}" if rc < 0 else f"exited with status {rc}"
        err = tail(child.stderr_path, 400).replace("\n", " | ")
        self._fail("ECU", f"process (pid {child.proc.pid}) {how}" + (f"; its stderr: {err}" if err else ""),
                   self.now_s)

    def _no_answer(self, waited_s: float) -> None:
        """Lockstep: the node's tick found no BrakeCmd within ``waited_s`` of wall time (node thread)."""
        self._ecu_lost = True
        self._poll_ecu()
        if self._fatal is not None or self._closing:
            return
        t = self._now_node(None)
        k = int(round(t / self.period_s))
        cmd = self.command_frame
        last = self.store.values.get(f"{cmd}.EcuMode")
        since = f"last {cmd} at {last.time_s:.3f} s" if last is not None else f"no {cmd} ever"
        app = self.ecu_app
        ecu_thread = getattr(self, "_ecu_thread", None)
        if app is not None and ecu_thread is not None and ecu_thread.is_alive() and app.cycle_count < self._ticks:
            what = (f"hung: its cycle {app.cycle_count} (period {k}, {t:.3f} s) had not returned after "
                    f"{waited_s:g} s of wall time ({since})")
        elif app is not None:
            what = (f"fell silent: it ran its cycle of period {k} ({t:.3f} s) but sent no {cmd} within "
                    f"{waited_s:g} s of wall time ({since})")
        else:
            what = (f"did not answer period {k} ({t:.3f} s) within {waited_s:g} s of wall time: hung or silent, "
                    f"its process still running ({since})")
        self._fail("ECU", what, t)

    def _watch_frame(self, name: str, decoded: dict, t: float) -> None:
        """Events a frame shows: the vehicle's fallback (VehicleTruth), an ECU restart (EcuTiming's cycle count)."""
        if name == self.truth_frame:
            fb = bool(decoded.get("FallbackActive", 0))
            if fb != self._fallback:
                self._fallback = fb
                if fb:
                    mode = self.store.values.get(f"{self.command_frame}.EcuMode")
                    why = ("the ECU commands FailSafe" if mode is not None and int(mode.value) == EcuMode.FAIL_SAFE
                           else f"no valid {self.command_frame} within its command timeout")
                    self.events.append(RigEvent(t, "vehicle", f"brakes conventionally (fallback): {why}"))
                else:
                    self.events.append(RigEvent(t, "vehicle", "back under the ECU's command"))
        elif name == "EcuTiming":
            n = int(decoded.get("CycleCount", 0))
            last, self._ecu_cycle_count = self._ecu_cycle_count, n
            if last is None or n >= last:
                return
            wrap = _cycle_count_max() + 1
            if last + 4 * _timing_step() < wrap:  # not a wrap: counted down, the ECU started again
                self._fail("ECU", f"restarted: EcuTiming.CycleCount went from {last} to {n}", t)

    def _raise_node_error(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            if isinstance(err, RigError):
                raise RigError(str(err)) from err
            raise RigError(f"the rig's node failed: {type(err).__name__}: {err}") from err

    # ------------------------------------------------------------------ lockstep node side
    def _now_node(self, msg) -> float:
        """Rig time of a frame the node sends (msg None) or reads: simulated period (lockstep), else wall."""
        if self.mode == "lockstep":
            if self.node is not None:
                return self.node.veh.k * self.period_s
            return self._k * self.period_s
        ts = getattr(msg, "timestamp", 0.0) if msg is not None else 0.0
        return ts - self._t0_wall if ts else time.monotonic() - self._t0

    def _vehicle_loop(self) -> None:
        from plant_hil.nodes.vehicle_runtime import run_lockstep

        outcome = run_lockstep(self.node, self._gate)
        with self._cv:
            self._ended = self._ended or (
                f"the vehicle {'stopped' if self._vehicle_stopped() else 'reached max_time_s'} "
                f"at {self.node.veh.time_s:.3f} s" if outcome == "finished" else outcome)
            self._cv.notify_all()

    def _vehicle_stopped(self) -> bool:
        veh = self.node.veh
        return bool(veh.stopped if self.four_wheel else veh.car.stopped)

    def _stimulus_loop(self) -> None:
        tap = self._tap
        tick = codec.frame_codec("LockstepTick").encode
        n = int(round(self.scenario.run.max_time_s / self.period_s))
        for k in range(n + 1):
            self._k = k
            if self._gate():
                return
            t = k * self.period_s
            for msg in self.il.due(t):
                tap.send(msg)
            tap.send(tick((k,)))  # end of period k: the ECU runs one cycle and answers once
            tap.recv(0.0 if self._ecu_lost else self.config.answer_timeout_s)
        with self._cv:
            self._ended = self._ended or f"the stimulus reached max_time_s at {n * self.period_s:.3f} s"
            self._cv.notify_all()

    def _gate(self) -> bool:
        """Start of a period (node thread): scheduled stimuli, then run on or pause. True = stop."""
        k = self.node.veh.k if self.node is not None else self._k
        with self._cv:
            self._k = k
            while self._sched and self._sched[0][0] <= k:
                self._sched.pop(0)[1]()
            while not self._closing:
                r = self._req
                if r is not None and r.hit is None and k <= r.end_k and self._fatal is None:  # a fatal event stops the clock
                    if self.node is not None and self.il.frames:
                        for msg in self.il.due(k * self.period_s):  # frames the test added beside the vehicle
                            self._vehicle_tap.send(msg)
                    return False
                if r is not None:
                    r.done = True
                    self._req = None
                self._paused = True
                self._cv.notify_all()
                self._cv.wait()
                self._paused = False
            return True

    def _observe(self, msg: can.Message, t: float) -> None:
        """Every frame the lockstep node sends or reads (node thread); real time: rt_rig._rt_consume."""
        self._observe_one(msg, t)

    def _observe_one(self, msg: can.Message, t: float, monitor_t: float | None = None) -> None:
        """``monitor_t``: the time the monitors judge the frame at, if not ``t`` (real time: rt_rig)."""
        self.frames.append((t, msg))
        res = self.store.update(msg, t)
        tm = t if monitor_t is None else monitor_t
        if tm <= self._monitor_until:  # beyond it while the real-time record settles before a judgment
            for m in self.monitors:
                m.on_frame(msg, tm, t)
        if res is not None and res[0] in _WATCHED and res[0] not in self.il.frames:  # not a frame the test sends
            self._watch_frame(res[0], res[1], t)
        r = self._req
        if r is None or r.cond is None or r.hit is not None or res is None:
            return
        if t < r.start_s - 1e-12 or t > r.end_s + 1e-9:
            return
        if r.cover is not None:
            r.cover.on_frame(res[0], t, res[1])
        if res[0] not in r.cond.frames or not self.store.carries(res, r.cond.signals):
            return
        vals = {s: self.store.values[s].value for s in r.cond.signals if s in self.store.values}
        matched = r.cond(vals)
        r.stats.add(vals, t, matched)
        if matched:
            r.hit = Hit(t, vals, t - r.start_s)
            if self.mode == "realtime":
                self._cv.notify_all()
