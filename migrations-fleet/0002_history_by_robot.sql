-- The history page and its total for one robot in a time window, with or without an outcome
-- (the fleet's `robot` filter): without these, PostgreSQL read every transfer of the window
-- across the fleet, or every transfer of the robot, to find the robot's few in the window.
CREATE INDEX transfers_robot_started ON transfers (robot_id, started_at DESC, local_id DESC);
CREATE INDEX transfers_robot_outcome_started ON transfers (robot_id, outcome, started_at DESC);
