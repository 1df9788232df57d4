//! Pictures (PNG): camera views, BEV plots.
