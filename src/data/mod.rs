//! K-Radar data: synthetic radar frames, file formats and readers.
