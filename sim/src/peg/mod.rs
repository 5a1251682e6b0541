//! The 7-DOF peg-insertion arm (being built).
