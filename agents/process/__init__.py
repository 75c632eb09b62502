"""The agent process: what runs aboard each UAV (``towline agent``), one process per UAV.

It talks to its own vehicle only (``vehicle``: MAVSDK, offboard acceleration setpoints), receives the signed
payload-IMU broadcast (``agents.payload_stream``), estimates the payload state (``agents.estimation``), and
every control period calls the same law functions as the study (``agents.uav_law``) and sends
``a = F / m + g e3`` (DESIGN.md); the chapter 6 winch leader also sends its torque and winch tensions
(``towline.winch_link``).  A follower receives its vehicle link and the payload stream, nothing else; no agent
reads another's estimate.  It publishes its own estimate on the monitoring bus (``context.MonitorTx``).

Clock: the payload stream's ``time_usec`` is the simulation (or field) clock every agent shares; the mission
starts at ``mission_start_s`` on it (observers start there, the leaders' reference step is
``reference.step_time_s`` after it).

The room:
    main       the entry: ``run_agent`` builds the context, connects, flies the phases, writes the statistics
    options    ``AgentOptions`` (its settings), ``AgentStats`` (``agents/uav_NN.json``), the mission window
    context    ``AgentContext``: what every phase flies with; the loop's pacing; the monitoring-bus sender
    vehicle    the vehicle link, the one MAVSDK user; ``telemetry``: what it reads, typed
    origin     where the vehicle's local frame sits in the shared one
    failsafe   stream loss and leader loss as a state machine, pure
    ground     phase: preflight, arming and the lift (``scenario.start = "ground"``)
    mission    phase: the laws at the control rate, the failsafes
    landing    phase: the landing and disarm (``scenario.finish = "land"``)

Each phase is ``async def fly(ctx) -> ExitReason`` (``towline.exit_reason``; the ground start returns None when
the lift is complete and the mission follows).  A failed check exits cleanly with ``exit_reason`` saying which;
the vehicle is handed back to hold at exit.  Safety: the commanded acceleration is limited in magnitude and
tilt, and a geofence around the start holds."""
