//! Small copies of the MRCLAM tables, in the published files' format (CRLF, tabs, four
//! header lines), for the parsers' tests.

use std::path::Path;

use super::{Mrclam, RobotData};
use crate::dataset::DatasetError;

pub const BARCODES_TXT: &str = "# UTIAS\r\n# produced\r\n# Barcode Data Fomat:\r\n# Subject #    Barcode #\r\n  1 \t   5 \r\n  2 \t  14 \r\n  6 \t  63 \r\n  7 \t  81 \r\n";
pub const LANDMARKS_TXT: &str = "# a\r\n# b\r\n# c\r\n# d\r\n  6 \t 0.58831396 \t -4.28264845 \t 0.00004570 \t 0.00027395 \r\n  7 \t 0.68214396 \t -4.44595833 \t 0.00005198 \t 0.00026762 \r\n";
pub const GT_TXT: &str = "# a\r\n# b\r\n# c\r\n# d\r\n1248444175.103 \t 1.41277290 \t -3.89107760 \t 2.26960000 \r\n1248444175.115 \t 1.41278500 \t -3.89107880 \t 2.26960000 \r\n";
pub const ODO_TXT: &str = "# a\r\n# b\r\n# c\r\n# d\r\n1248444187.156 \t  0.086 \t -0.398 \r\n1248444187.186 \t  0.086 \t -0.398 \r\n1248444187.186 \t  0.067 \t  0.000 \r\n";
pub const MEAS_TXT: &str = "# a\r\n# b\r\n# c\r\n# d\r\n1248444189.599 \t  14 \t  3.787 \t -0.257 \r\n1248444189.599 \t  63 \t  6.758 \t -0.005 \r\n1248444190.000 \t  43 \t  1.000 \t  0.100 \r\n1248444191.000 \t  81 \t  2.500 \t  0.200 \r\n";

/// A path for a message.
pub fn p(name: &str) -> &Path {
    Path::new(name)
}

/// The shared tables of the fixtures.
pub fn shared() -> Mrclam {
    Mrclam::parse((p("B.dat"), BARCODES_TXT), (p("L.dat"), LANDMARKS_TXT)).unwrap()
}

/// Robot 1's tables from the given texts, against [`shared`].
pub fn robot(gt: &str, odo: &str, meas: &str) -> Result<RobotData, DatasetError> {
    shared().parse_robot(1, (p("G.dat"), gt), (p("O.dat"), odo), (p("M.dat"), meas))
}
