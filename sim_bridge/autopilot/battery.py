"""A battery that drains with the power the rotors draw, and PX4's battery failsafe (``Battery``).

Power: momentum theory at a fixed rotor disc, ``P = P_hover (T / (m g))^1.5``, with ``P_hover = HOVER_W_PER_KG``
x mass (a typical multicopter's specific hover power; disarmed, the rotors draw nothing).  Energy: ``BAT1_CAPACITY``
mAh at the nominal ``BAT1_N_CELLS`` x ``NOMINAL_CELL_V``; the remaining fraction is what has not been drawn.
Voltage: PX4's linear model per cell, ``BAT1_V_EMPTY`` .. ``BAT1_V_CHARGED`` over the remaining fraction; the
current is the power over that voltage.

Failsafe (PX4 commander, ``COM_LOW_BAT_ACT``): below ``BAT_LOW_THR`` a warning; below ``BAT_CRIT_THR`` 2 Land or
3 Return (0: warning only); below ``BAT_EMERGEN_THR`` Land for 2 and 3.  Each level acts once, as PX4 does, and only
in the air."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.vehicles import GRAVITY_M_S2

HOVER_W_PER_KG = 150.0  # W of electrical power per kg hovering (multicopters measure 120-200 W/kg)

NOMINAL_CELL_V = 3.7  # LiPo


class Battery:
    """EmbeddedAutopilot's battery (a mixin: its state lives in ``EmbeddedAutopilot.__init__``: ``_bat_used_J``,
    ``_bat_power_W``, ``_bat_level``)."""

    @property
    def battery_remaining(self) -> float:
        """Fraction of the energy left, 0..1."""
        P = self._params
        energy = P["BAT1_CAPACITY"] * 1e-3 * 3600.0 * P["BAT1_N_CELLS"] * NOMINAL_CELL_V
        return max(0.0, 1.0 - self._bat_used_J / energy) if energy > 0 else 1.0

    def battery_voltage(self) -> float:
        P = self._params
        cell = P["BAT1_V_EMPTY"] + self.battery_remaining * (P["BAT1_V_CHARGED"] - P["BAT1_V_EMPTY"])
        return cell * P["BAT1_N_CELLS"]

    def battery_current(self) -> float:
        return self._bat_power_W / self.battery_voltage()

    def _step_battery(self, dt: float) -> None:
        if self.armed:
            weight = self.mass_kg * GRAVITY_M_S2
            thrust = self._thrust_fraction * self.max_thrust_N
            self._bat_power_W = HOVER_W_PER_KG * self.mass_kg * (max(thrust, 0.0) / weight) ** 1.5
        else:
            self._bat_power_W = 0.0
        self._bat_used_J += self._bat_power_W * dt
        self._battery_failsafe()

    def _battery_failsafe(self) -> None:
        P = self._params
        r = self.battery_remaining
        level = 3 if r < P["BAT_EMERGEN_THR"] else 2 if r < P["BAT_CRIT_THR"] else 1 if r < P["BAT_LOW_THR"] else 0
        if level <= self._bat_level:
            return
        self._bat_level = level
        act = int(P["COM_LOW_BAT_ACT"])
        words = {1: "low", 2: "critical", 3: "emergency"}[level]
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Battery {words}: {100 * r:.0f} % remaining")
        if level == 1 or act not in (2, 3) or not self.armed or self.landed:
            return
        self._begin_failsafe()
        if level == 2 and act == 3 and self._start_rtl() == mavlink.MAV_RESULT_ACCEPTED:
            return
        if self.nav_state != "AUTO_LAND":
            self._start_land()

    def _battery_charge_state(self) -> int:
        return {0: mavlink.MAV_BATTERY_CHARGE_STATE_OK, 1: mavlink.MAV_BATTERY_CHARGE_STATE_LOW,
                2: mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL,
                3: mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY}[self._bat_level]  # fmt: skip

    def _msg_battery_status(self):
        P = self._params
        n = int(P["BAT1_N_CELLS"])
        cell_mv = int(round(1000.0 * self.battery_voltage() / n))
        cells = [cell_mv] * min(n, 10) + [65535] * (10 - min(n, 10))
        used_mah = int(round(self._bat_used_J / (n * NOMINAL_CELL_V) / 3.6))
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            int(round(self.battery_current() * 100.0)), used_mah, int(round(self._bat_used_J / 100.0)),
            int(round(100.0 * self.battery_remaining)), 0, self._battery_charge_state(),
        )  # fmt: skip
