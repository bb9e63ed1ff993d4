//! The unit conversions robot-core makes, in one place so the rule "metres, radians and seconds
//! inside" can be checked: `config.rs` converts a robot file to SI once with the `*_from_*`
//! functions here, and the few edges that speak a person's units use them too — an input given in
//! mm (a patient's height, a seat height) and a message or report that names a parameter-file key
//! in that key's unit (`lift.travel_mm`, `comfort.body_angle_max_deg`).
//!
//! Two kinds of conversion back to a person's unit: [`mm_from_m`], [`deg_from_rad`] and
//! [`ms_from_s`] convert a computed value (a joint angle, a distance off the path) as it is, and
//! [`file_mm`], [`file_deg`] and [`file_ms`] give back a parameter as its file wrote it. The
//! second kind rounds, because 1001 mm → m → mm is 1000.9999999999999: to 1e-9 of the unit, which
//! returns exactly a number written with up to nine decimals (and any other value within 1e-9).

/// Going back to a file's unit rounds to this many parts of the unit.
const FILE_RESOLUTION: f64 = 1e9;

/// Metres from millimetres.
pub fn m_from_mm(mm: f64) -> f64 {
    mm / 1000.0
}

/// Millimetres from metres, for a computed value reported in mm.
pub fn mm_from_m(m: f64) -> f64 {
    m * 1000.0
}

/// A length parameter in mm as its file wrote it (rounded to 1e-9 mm).
pub fn file_mm(m: f64) -> f64 {
    to_file_resolution(mm_from_m(m))
}

/// Radians from degrees.
pub fn rad_from_deg(deg: f64) -> f64 {
    deg.to_radians()
}

/// Degrees from radians, for a computed angle reported in degrees.
pub fn deg_from_rad(rad: f64) -> f64 {
    rad.to_degrees()
}

/// An angle parameter in degrees as its file wrote it (rounded to 1e-9 degrees).
pub fn file_deg(rad: f64) -> f64 {
    to_file_resolution(deg_from_rad(rad))
}

/// Seconds from milliseconds.
pub fn s_from_ms(ms: f64) -> f64 {
    ms / 1000.0
}

/// Milliseconds from seconds, for a computed time reported in ms.
pub fn ms_from_s(s: f64) -> f64 {
    s * 1000.0
}

/// A time parameter in ms as its file wrote it (rounded to 1e-9 ms).
pub fn file_ms(s: f64) -> f64 {
    to_file_resolution(ms_from_s(s))
}

/// Kilopascals, the project's unit of pressure (parameter files, maps, reports), from pascals.
pub fn kpa_from_pa(pa: f64) -> f64 {
    pa / 1000.0
}

/// `value` rounded to 1e-9; a value too large for that resolution to matter is returned as it is.
fn to_file_resolution(value: f64) -> f64 {
    let scaled = value * FILE_RESOLUTION;
    // Beyond 2^53 every double is an integer already; rounding there could only lose the value.
    if scaled.abs() < 9.0e15 {
        scaled.round() / FILE_RESOLUTION
    } else {
        value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_value_comes_back_as_written() {
        for mm in [1001.0, 0.1, 450.0, 12.345, 9999.999, -3.3, 0.0] {
            assert_eq!(file_mm(m_from_mm(mm)), mm, "{mm} mm");
        }
        for deg in [10.0, 25.0, 17.5, -90.0, 0.3, 359.9] {
            assert_eq!(file_deg(rad_from_deg(deg)), deg, "{deg} degrees");
        }
        for ms in [0.5, 1500.0, 40.0, 33.3] {
            assert_eq!(file_ms(s_from_ms(ms)), ms, "{ms} ms");
        }
        // Without the rounding the first of these is not so.
        assert_ne!(mm_from_m(m_from_mm(1001.0)), 1001.0);
    }

    #[test]
    fn non_finite_values_pass_through() {
        assert!(file_mm(f64::NAN).is_nan());
        assert_eq!(file_mm(f64::INFINITY), f64::INFINITY);
        assert_eq!(file_deg(f64::NEG_INFINITY), f64::NEG_INFINITY);
    }
}
