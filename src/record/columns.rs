//! Rows of components over a block of steps, encoded as Arrow columns: one serialisation
//! and one chunk per entity and block instead of one per entity and step.

use crate::estimator::Snapshot;
use crate::geometry::Pose2;
use rerun::components::{self, DrawOrder, Position2D, Radius, ShowLabels, Text, Vector2D};
use rerun::datatypes::{Float64, UInt32};
use rerun::external::arrow::array::{ArrayRef, UInt32Array};
use rerun::log::TimeColumn;
use rerun::time::TimeType;
use rerun::{
    Arrows2D, Color, ComponentDescriptor, LineStrips2D, Loggable, Points2D, RecordingStream,
    Scalars, SerializationResult, SerializedComponentBatch, SerializedComponentColumn, TextLog,
    Timeline,
};
use std::borrow::Cow;
use std::sync::Arc;

pub(super) fn xy(p: &nalgebra::Vector2<f64>) -> [f32; 2] {
    [p.x as f32, p.y as f32]
}

pub(super) fn heading(p: &Pose2, length: f64) -> [f32; 2] {
    [
        (length * p.theta.cos()) as f32,
        (length * p.theta.sin()) as f32,
    ]
}

pub(super) fn u32_array(v: Vec<u32>) -> ArrayRef {
    Arc::new(UInt32Array::from(v))
}

/// A matrix's entries in row-major order.
pub(super) fn row_major<const R: usize, const C: usize>(
    m: &nalgebra::SMatrix<f64, R, C>,
) -> impl Iterator<Item = f64> + '_ {
    (0..R).flat_map(move |i| (0..C).map(move |j| m[(i, j)]))
}

/// Row-major entries of each instance's `D × D` covariance (`N = D²` entries), nulls for an
/// instance that has none (a fixed pose, a landmark whose covariance was not computed): no
/// number stands in for a covariance that does not exist.
pub(super) fn covariances<'a, const D: usize, const N: usize>(
    covs: impl Iterator<Item = Option<&'a nalgebra::SMatrix<f64, D, D>>> + 'a,
) -> impl Iterator<Item = Option<Float64>> + 'a {
    const { assert!(N == D * D) };
    covs.flat_map(|c| {
        let mut entries = [None; N];
        if let Some(c) = c {
            for (e, v) in entries.iter_mut().zip(row_major(c)) {
                *e = Some(Float64(v));
            }
        }
        entries
    })
}

/// One component over the rows of a block: every row's values end to end, and how many
/// belong to each row. Serialised once per block, not once per row.
pub(super) struct Column<T> {
    pub(super) values: Vec<Option<T>>,
    pub(super) lengths: Vec<usize>,
}

impl<T> Default for Column<T> {
    fn default() -> Self {
        Self {
            values: Vec::new(),
            lengths: Vec::new(),
        }
    }
}

impl<T: Loggable> Column<T> {
    /// Adds a row of values, `None` for a null.
    pub(super) fn push_opt(&mut self, row: impl IntoIterator<Item = Option<T>>) {
        let before = self.values.len();
        self.values.extend(row);
        self.lengths.push(self.values.len() - before);
    }

    /// Adds a row of values.
    pub(super) fn push(&mut self, row: impl IntoIterator<Item = impl Into<T>>) {
        self.push_opt(row.into_iter().map(|v| Some(v.into())));
    }

    /// Adds a row of one value.
    pub(super) fn one(&mut self, value: impl Into<T>) {
        self.push([value]);
    }

    /// The block's rows as a column of `descriptor`, none if no row has this component;
    /// the column is empty afterwards (and keeps its allocations for the next block).
    pub(super) fn take(
        &mut self,
        descriptor: ComponentDescriptor,
    ) -> SerializationResult<Option<SerializedComponentColumn>> {
        if self.lengths.is_empty() {
            return Ok(None);
        }
        let array = T::to_arrow_opt(self.values.iter().map(|v| v.as_ref().map(Cow::Borrowed)));
        self.values.clear();
        let lengths = self.lengths.drain(..);
        SerializedComponentBatch::new(array?, descriptor)
            .partitioned(lengths)
            .map(Some)
    }
}

/// The components of one kind of entity, as columns over a block.
pub(super) trait Components: Default {
    /// Every component some row has, as columns; the components are empty afterwards.
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>>;
}

/// The taken columns that exist.
pub(super) fn present(
    columns: impl IntoIterator<Item = SerializationResult<Option<SerializedComponentColumn>>>,
) -> SerializationResult<Vec<SerializedComponentColumn>> {
    columns
        .into_iter()
        .filter_map(std::result::Result::transpose)
        .collect()
}

/// Arrows (poses) per row and their numbers (`steps`, `pose`, `covariance`).
#[derive(Default)]
pub(super) struct Arrows {
    pub(super) vectors: Column<Vector2D>,
    pub(super) origins: Column<Position2D>,
    pub(super) colors: Column<Color>,
    pub(super) radii: Column<Radius>,
    pub(super) steps: Column<UInt32>,
    pub(super) pose: Column<Float64>,
    pub(super) covariance: Column<Float64>,
}

impl Arrows {
    /// A row of arrows `length` long along the headings of `poses`.
    pub(super) fn poses<'a>(
        &mut self,
        poses: impl Iterator<Item = &'a Pose2> + Clone,
        length: f64,
        color: [u8; 4],
        radius: f32,
    ) {
        self.vectors.push(poses.clone().map(|p| heading(p, length)));
        self.origins.push(poses.map(|p| xy(&p.translation())));
        self.colors.one(color);
        self.radii.one(radius);
    }
}

impl Components for Arrows {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([
            self.vectors.take(Arrows2D::descriptor_vectors()),
            self.origins.take(Arrows2D::descriptor_origins()),
            self.colors.take(Arrows2D::descriptor_colors()),
            self.radii.take(Arrows2D::descriptor_radii()),
            self.steps.take(ComponentDescriptor::partial("steps")),
            self.pose.take(ComponentDescriptor::partial("pose")),
            self.covariance
                .take(ComponentDescriptor::partial("covariance")),
        ])
    }
}

/// Labelled points per row and their numbers (`ids`, `covariance`).
#[derive(Default)]
pub(super) struct Points {
    pub(super) positions: Column<Position2D>,
    pub(super) colors: Column<Color>,
    pub(super) radii: Column<Radius>,
    pub(super) labels: Column<Text>,
    pub(super) show_labels: Column<ShowLabels>,
    pub(super) draw_order: Column<DrawOrder>,
    pub(super) ids: Column<UInt32>,
    pub(super) covariance: Column<Float64>,
}

impl Points {
    /// A row of points labelled by ID.
    pub(super) fn labelled<'a>(
        &mut self,
        points: impl Iterator<Item = (u32, &'a nalgebra::Vector2<f64>)> + Clone,
        color: [u8; 4],
        radius: f32,
        show_labels: bool,
    ) {
        self.positions.push(points.clone().map(|(_, p)| xy(p)));
        self.labels
            .push(points.clone().map(|(id, _)| id.to_string()));
        self.ids.push(points.map(|(id, _)| id));
        self.colors.one(color);
        self.radii.one(radius);
        self.show_labels.one(show_labels);
    }
}

impl Components for Points {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([
            self.positions.take(Points2D::descriptor_positions()),
            self.radii.take(Points2D::descriptor_radii()),
            self.colors.take(Points2D::descriptor_colors()),
            self.labels.take(Points2D::descriptor_labels()),
            self.show_labels.take(Points2D::descriptor_show_labels()),
            self.draw_order.take(Points2D::descriptor_draw_order()),
            self.ids.take(ComponentDescriptor::partial("ids")),
            self.covariance
                .take(ComponentDescriptor::partial("covariance")),
        ])
    }
}

/// Line strips over the rows of a block, their points end to end: like a
/// `Column<LineStrip2D>` without a vector per strip.
#[derive(Default)]
pub(super) struct StripColumn {
    /// x, y of every point.
    pub(super) coordinates: Vec<f32>,
    /// Points per strip.
    pub(super) points: Vec<usize>,
    /// Strips per row.
    pub(super) lengths: Vec<usize>,
}

impl StripColumn {
    /// Adds a row of strips.
    pub(super) fn push<S: IntoIterator<Item = [f32; 2]>>(
        &mut self,
        strips: impl IntoIterator<Item = S>,
    ) {
        let before = self.points.len();
        for strip in strips {
            let start = self.coordinates.len();
            self.coordinates.extend(strip.into_iter().flatten());
            self.points.push((self.coordinates.len() - start) / 2);
        }
        self.lengths.push(self.points.len() - before);
    }

    /// The block's rows as a column of `descriptor`, as [`Column::take`] does.
    pub(super) fn take(
        &mut self,
        descriptor: ComponentDescriptor,
    ) -> SerializationResult<Option<SerializedComponentColumn>> {
        use rerun::external::arrow::array::{FixedSizeListArray, Float32Array, ListArray};
        use rerun::external::arrow::buffer::OffsetBuffer;
        use rerun::external::arrow::datatypes::{DataType, Field};
        if self.lengths.is_empty() {
            return Ok(None);
        }
        // The layout `LineStrip2D` serialises to: a list of `Vec2D` (two f32) per strip.
        let coordinates = Float32Array::from(std::mem::take(&mut self.coordinates));
        let offsets = OffsetBuffer::from_lengths(self.points.drain(..));
        let lengths = self.lengths.drain(..);
        let points = FixedSizeListArray::try_new(
            Arc::new(Field::new("item", DataType::Float32, false)),
            2,
            Arc::new(coordinates),
            None,
        )?;
        let strips = ListArray::try_new(
            Arc::new(Field::new(
                "item",
                rerun::datatypes::Vec2D::arrow_datatype(),
                false,
            )),
            offsets,
            Arc::new(points),
            None,
        )?;
        SerializedComponentBatch::new(Arc::new(strips), descriptor)
            .partitioned(lengths)
            .map(Some)
    }
}

/// Line strips per row (ellipses, observation rays, a trajectory chunk) and their `ids`.
#[derive(Default)]
pub(super) struct Strips {
    pub(super) strips: StripColumn,
    pub(super) colors: Column<Color>,
    pub(super) radii: Column<Radius>,
    pub(super) ids: Column<UInt32>,
}

impl Strips {
    pub(super) fn row<S: IntoIterator<Item = [f32; 2]>>(
        &mut self,
        strips: impl IntoIterator<Item = S>,
        color: [u8; 4],
        radius: f32,
    ) {
        self.strips.push(strips);
        self.colors.one(color);
        self.radii.one(radius);
    }
}

impl Components for Strips {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([
            self.strips.take(LineStrips2D::descriptor_strips()),
            self.radii.take(LineStrips2D::descriptor_radii()),
            self.colors.take(LineStrips2D::descriptor_colors()),
            self.ids.take(ComponentDescriptor::partial("ids")),
        ])
    }
}

/// One scalar per row.
#[derive(Default)]
pub(super) struct Series {
    pub(super) scalars: Column<components::Scalar>,
}

impl Components for Series {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([self.scalars.take(Scalars::descriptor_scalars())])
    }
}

/// Log lines.
#[derive(Default)]
pub(super) struct Lines {
    pub(super) text: Column<Text>,
    pub(super) level: Column<components::TextLogLevel>,
}

impl Components for Lines {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([
            self.text.take(TextLog::descriptor_text()),
            self.level.take(TextLog::descriptor_level()),
        ])
    }
}

/// A row's place on the `step` and `time` timelines.
#[derive(Debug, Clone, Copy)]
pub(super) struct Time {
    pub(super) step: i64,
    /// Simulated time in nanoseconds.
    pub(super) nanos: i64,
}

impl Time {
    pub(super) fn of(s: &Snapshot) -> Self {
        let nanos = std::time::Duration::try_from_secs_f64(s.time.max(0.0))
            .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX));
        Self {
            step: s.step as i64,
            nanos,
        }
    }

    pub(super) fn set(&self, rec: &RecordingStream) {
        rec.set_time_sequence("step", self.step);
        rec.set_time("time", std::time::Duration::from_nanos(self.nanos as u64));
    }
}

/// One entity's rows over the current block of steps: their times and components.
#[derive(Default)]
pub(super) struct Entity<C> {
    pub(super) steps: Vec<i64>,
    pub(super) nanos: Vec<i64>,
    pub(super) components: C,
}

/// A chunk to send: the entity path below the target's prefix, the rows' times, the
/// components.
pub(super) type BlockChunk = (String, [TimeColumn; 2], Vec<SerializedComponentColumn>);

impl<C: Components> Entity<C> {
    /// Starts a row at `t`; the caller adds one row to each component this entity has.
    pub(super) fn row(&mut self, t: Time) -> &mut C {
        self.steps.push(t.step);
        self.nanos.push(t.nanos);
        &mut self.components
    }

    /// The block's rows as a chunk of `path`, none if there are none.
    pub(super) fn take(&mut self, path: String) -> SerializationResult<Option<BlockChunk>> {
        if self.steps.is_empty() {
            return Ok(None);
        }
        let times = [
            TimeColumn::new_sequence("step", self.steps.drain(..)),
            TimeColumn::new(
                None,
                Timeline::new("time", TimeType::DurationNs),
                self.nanos.drain(..).collect(),
            ),
        ];
        Ok(Some((path, times, self.components.take()?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;
    use rerun::components::LineStrip2D;
    use rerun::external::arrow::array::{Array as _, AsArray as _};
    use rerun::external::arrow::datatypes::Float64Type;

    #[test]
    fn strip_columns_serialise_as_line_strips() {
        let rows: [Vec<Vec<[f32; 2]>>; 3] = [
            vec![vec![[0.0, 1.0], [2.0, 3.0]], vec![[4.0, 5.0]]],
            vec![],
            vec![vec![[6.0, 7.0], [8.0, 9.0], [10.0, 11.0]]],
        ];
        let mut column = StripColumn::default();
        for row in &rows {
            column.push(row.iter().map(|s| s.iter().copied()));
        }
        let ours = column
            .take(LineStrips2D::descriptor_strips())
            .unwrap()
            .unwrap();
        let strips: Vec<LineStrip2D> = rows.iter().flatten().map(LineStrip2D::from).collect();
        let theirs = SerializedComponentBatch::new(
            LineStrip2D::to_arrow(strips.iter().map(Cow::Borrowed)).unwrap(),
            LineStrips2D::descriptor_strips(),
        )
        .partitioned(rows.iter().map(Vec::len))
        .unwrap();
        assert_eq!(ours.list_array, theirs.list_array);
        assert!(column
            .take(LineStrips2D::descriptor_strips())
            .unwrap()
            .is_none());
    }

    #[test]
    fn missing_covariances_are_nulls_not_numbers() {
        let c = Matrix3::new(1.0, 2.0, 3.0, 2.0, 5.0, 6.0, 3.0, 6.0, 9.0);
        let mut column = Column::<Float64>::default();
        column.push_opt(covariances::<3, 9>([Some(&c), None].into_iter()));
        let taken = column
            .take(ComponentDescriptor::partial("covariance"))
            .unwrap()
            .unwrap();
        let row = taken.list_array.value(0);
        let values = row.as_primitive::<Float64Type>();
        assert_eq!(values.len(), 18);
        assert_eq!(values.null_count(), 9);
        let first: Vec<f64> = (0..9).map(|i| values.value(i)).collect();
        assert_eq!(first, [1.0, 2.0, 3.0, 2.0, 5.0, 6.0, 3.0, 6.0, 9.0]);
        assert!((9..18).all(|i| values.is_null(i)));
    }
}
