//! LQR backward and forward passes, the KL between linear-Gaussian controllers, and the η dual
//! search for the KL-constrained C-step (DESIGN.md §4).
