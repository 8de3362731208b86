//! K-Radar evaluation: AP_3D and AP_BEV.
