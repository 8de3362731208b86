//! Weather conditions of a synthetic frame and their effect on the radar.
//!
//! Contract: each condition maps to a fixed [`WeatherParams`]: a raised noise
//! floor (dB over thermal), a one-way attenuation (dB/km, applied twice:
//! out and back), a volume-clutter level (precipitation backscatter, dB over
//! the thermal floor at 10 m, falling as 1/r^2 because the illuminated volume
//! grows as r^2 and the radar equation falls as r^4), and ground-clutter
//! multipliers (wet or snow-covered road and snow banks return more).

use serde::{Deserialize, Serialize};

/// The simulated weather conditions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Weather {
    Clear,
    Rain,
    Sleet,
    Snow,
}

/// Either one condition for every frame, or a per-frame draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeatherChoice {
    Fixed(Weather),
    /// Each frame draws its condition (clear 50%, rain 20%, sleet 10%, snow 20%).
    Mixed,
}

/// How a condition changes the measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WeatherParams {
    /// Noise floor raise over the thermal floor, dB.
    pub noise_db: f64,
    /// One-way specific attenuation at 77 GHz, dB/km.
    pub atten_db_per_km: f64,
    /// Volume clutter at 10 m relative to the thermal floor, dB; `None` for none.
    pub volume_db_at_10m: Option<f64>,
    /// Multiplier of the number of ground-clutter scatterers.
    pub ground_count: f64,
    /// Multiplier of the ground scatterers' radar cross-section.
    pub ground_rcs: f64,
}

impl Weather {
    pub const ALL: [Weather; 4] = [Weather::Clear, Weather::Rain, Weather::Sleet, Weather::Snow];

    /// Lower-case name, as on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Weather::Clear => "clear",
            Weather::Rain => "rain",
            Weather::Sleet => "sleet",
            Weather::Snow => "snow",
        }
    }

    pub fn from_name(s: &str) -> Option<Weather> {
        Weather::ALL.into_iter().find(|w| w.name() == s.trim())
    }

    /// The model parameters (see the module docs and docs/radar-data.md).
    pub fn params(self) -> WeatherParams {
        match self {
            Weather::Clear => WeatherParams {
                noise_db: 0.0,
                atten_db_per_km: 0.0,
                volume_db_at_10m: None,
                ground_count: 1.0,
                ground_rcs: 1.0,
            },
            // Heavy rain (about 25 mm/h) at 77 GHz: about 10 dB/km one way.
            Weather::Rain => WeatherParams {
                noise_db: 1.5,
                atten_db_per_km: 10.0,
                volume_db_at_10m: Some(6.0),
                ground_count: 1.5,
                ground_rcs: 1.5,
            },
            Weather::Sleet => WeatherParams {
                noise_db: 2.5,
                atten_db_per_km: 14.0,
                volume_db_at_10m: Some(8.0),
                ground_count: 2.0,
                ground_rcs: 2.0,
            },
            Weather::Snow => WeatherParams {
                noise_db: 2.0,
                atten_db_per_km: 6.0,
                volume_db_at_10m: Some(4.0),
                ground_count: 3.0,
                ground_rcs: 3.0,
            },
        }
    }
}

impl WeatherChoice {
    /// Parses `clear|rain|sleet|snow|mixed`.
    pub fn from_name(s: &str) -> Option<WeatherChoice> {
        if s.trim() == "mixed" {
            Some(WeatherChoice::Mixed)
        } else {
            Weather::from_name(s).map(WeatherChoice::Fixed)
        }
    }

    /// The condition for a frame, given a uniform draw `u` in [0, 1).
    pub fn pick(self, u: f64) -> Weather {
        match self {
            WeatherChoice::Fixed(w) => w,
            WeatherChoice::Mixed => {
                if u < 0.5 {
                    Weather::Clear
                } else if u < 0.7 {
                    Weather::Rain
                } else if u < 0.8 {
                    Weather::Sleet
                } else {
                    Weather::Snow
                }
            }
        }
    }
}
