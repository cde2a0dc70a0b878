//! Where a map's pixels are: the leaf vocabulary every stage shares. [`Interval`] and [`Rect`]
//! (regions of a map), [`Frame`] (a stored rectangle of a map, or a ring of its rows) and
//! [`MapRef`] / [`MapMut`] (a frame's elements with the map's size). Depends on nothing else
//! in the crate.

/// Half-open interval `[start, end)` on one axis of a map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Interval {
    /// First index.
    pub start: usize,
    /// One past the last index.
    pub end: usize,
}

impl Interval {
    /// Number of indices.
    pub fn len(&self) -> usize {
        self.end.saturating_sub(self.start)
    }
    /// Whether the interval is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Grown by `m` on both sides, clipped to `[0, n)`.
    pub fn expand(self, m: usize, n: usize) -> Interval {
        Interval {
            start: self.start.saturating_sub(m),
            end: self.end.saturating_add(m).min(n),
        }
    }
    /// Whether `other` lies inside `self`.
    pub fn contains(&self, other: &Interval) -> bool {
        other.start >= self.start && other.end <= self.end
    }
}

/// A rectangle of a map: columns `x`, rows `y`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rect {
    /// Columns.
    pub x: Interval,
    /// Rows.
    pub y: Interval,
}

impl Rect {
    /// Number of pixels.
    pub fn area(&self) -> usize {
        self.x.len() * self.y.len()
    }
    /// Grown by `m` on every side, clipped to a `w × h` map.
    pub fn expand(self, m: usize, w: usize, h: usize) -> Rect {
        Rect {
            x: self.x.expand(m, w),
            y: self.y.expand(m, h),
        }
    }
    /// Whether `other` lies inside `self`.
    pub fn contains(&self, other: &Rect) -> bool {
        self.x.contains(&other.x) && self.y.contains(&other.y)
    }
}

/// A stored rectangle of a map: pixel `(x, y)` (map coordinates) starts at element
/// `(row·width + (x − x0))·channels`, with `row = y − y0` — or, in a ring frame (the rolling
/// line buffers of the streamed schedule, [`crate::plan::Schedule::Rows`]), `row = y mod
/// height`, so a row keeps its place while the window `[y0, y0 + height)` moves down.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    /// Map column of the first stored column.
    pub x0: usize,
    /// Map row of the first stored row.
    pub y0: usize,
    /// Stored columns.
    pub width: usize,
    /// Stored rows.
    pub height: usize,
    /// Channels per pixel.
    pub channels: usize,
    /// Rows are stored at `y mod height` instead of `y − y0`.
    pub ring: bool,
}

impl Frame {
    /// A frame covering `rect` with `channels` channels.
    pub fn of(rect: &Rect, channels: usize) -> Frame {
        Frame {
            x0: rect.x.start,
            y0: rect.y.start,
            width: rect.x.len(),
            height: rect.y.len(),
            channels,
            ring: false,
        }
    }
    /// A ring frame of `rows` rows whose current window starts at `y0`, columns `x`.
    pub fn ring(x: Interval, y0: usize, rows: usize, channels: usize) -> Frame {
        Frame {
            x0: x.start,
            y0,
            width: x.len(),
            height: rows,
            channels,
            ring: true,
        }
    }
    /// The rectangle this frame stores.
    pub fn rect(&self) -> Rect {
        Rect {
            x: Interval {
                start: self.x0,
                end: self.x0 + self.width,
            },
            y: Interval {
                start: self.y0,
                end: self.y0 + self.height,
            },
        }
    }
    /// Elements stored (`width·height·channels`), `None` on overflow.
    pub fn len(&self) -> Option<usize> {
        self.width
            .checked_mul(self.height)?
            .checked_mul(self.channels)
    }
    /// Whether the frame stores nothing.
    pub fn is_empty(&self) -> bool {
        self.len() == Some(0)
    }
    /// Element index of channel 0 of map pixel `(x, y)`; the pixel must be in the frame.
    #[inline]
    pub fn index(&self, x: usize, y: usize) -> usize {
        let row = if self.ring {
            // A ring of 0 rows stores nothing; 0 keeps the index defined.
            y.checked_rem(self.height).unwrap_or(0)
        } else {
            y - self.y0
        };
        (row * self.width + (x - self.x0)) * self.channels
    }
}

/// A stored region of a map and the map's size.
#[derive(Debug, Clone, Copy)]
pub struct MapRef<'b> {
    /// The stored elements.
    pub data: &'b [i8],
    /// How they are laid out.
    pub frame: Frame,
    /// Map width.
    pub width: usize,
    /// Map height.
    pub height: usize,
}

impl MapRef<'_> {
    /// Whether `rect` is empty or inside the frame, and the buffer holds the frame.
    pub(crate) fn holds(&self, rect: &Rect) -> bool {
        rect.area() == 0
            || (self.frame.rect().contains(rect)
                && self.frame.len().is_some_and(|n| n <= self.data.len()))
    }
}

/// A conv's output map: the mutable twin of [`MapRef`].
#[derive(Debug)]
pub struct MapMut<'b> {
    /// The stored elements.
    pub data: &'b mut [i8],
    /// How they are laid out.
    pub frame: Frame,
    /// Map width.
    pub width: usize,
    /// Map height.
    pub height: usize,
}
