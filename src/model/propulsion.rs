//! Propulsion and input switch (in progress)
