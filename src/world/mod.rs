//! The embedded synthetic driving benchmark (issue #2): simulator, scenarios, cameras.
