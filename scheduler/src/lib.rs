//! The scheduler: at every 600 s window boundary it receives an actor's window report and answers
//! with the demand mixture for the next window (fixed, random, or chosen by the CB-WCE).
//!
//! Empty until the scheduler issue lands; the actor applies the baseline demand meanwhile.
